"""Drawer-insert's kernels against NumPy references, its cabinet placement and drawer, its success
rule, and a scripted solution."""

import numpy as np
import pytest
import torch

from symdex.sim.simulation import SimConfig, Simulation
from symdex.sim.symmetry import rotation_matrices as quat_to_matrix
from symdex.tasks.base import EnvConfig
from symdex.tasks.drawer_insert import DrawerInsertConfig, DrawerInsertEnv
from symdex.tasks.drawer_insert.scene import DRAWER_TRAVEL, HANDLE_OFFSET, TOY_REST
from symdex.tasks.drawer_insert.script import scripted_solution
from symdex.tasks.scripting import follow_plans
from holding import assert_finishing_outweighs_holding
from physics import PHYSICS
from world_state import write_worlds

RNG = np.random.default_rng(8)


@pytest.fixture(scope="module")
def env() -> DrawerInsertEnv:
    return DrawerInsertEnv(DrawerInsertConfig(env=EnvConfig(num_envs=4, seed=3)))


def set_state(env, q, toy_p, opening, element, actions):
    sim, n = env.sim, env.num_envs
    joint_q = sim.state_0.joint_q.numpy()
    slide = env.cabinet.joints["slide"]
    toy = env.objects.objects[0]
    for w in range(n):
        c = w * sim.coords_per_world
        joint_q[c + toy.coord:c + toy.coord + 7] = [*toy_p[w], 0.0, 0.0, 0.0, 1.0]
        joint_q[c + slide.coord] = opening[w]
    write_worlds(env, q, joint_q, element, actions)


def random_state(env, seed):
    rng = np.random.default_rng(seed)
    n = env.num_envs
    lower, upper = env.sim.joint_limits()
    q = rng.uniform(np.maximum(lower, -np.pi), np.minimum(upper, np.pi), (n, env.num_actions))
    toy = rng.uniform([-0.1, -0.45, 0.02], [0.4, 0.45, 0.35], (n, 3))
    return q, toy, rng.uniform(0.0, DRAWER_TRAVEL, n), np.array([0, 1, 1, 0]), rng.uniform(-1, 1, (n, env.num_actions))


def handle(env, w):
    tray = env.sim.body_poses()[w, env.cabinet.bodies["tray"]].astype(np.float64)
    rotation = quat_to_matrix(tray[3:])
    return tray[:3] + rotation @ HANDLE_OFFSET, rotation


def test_observations_match_the_numpy_reference(env):
    d, sim = env.agent_action_dim, env.sim
    for seed in range(2):
        q, toy, opening, element, actions = random_state(env, seed)
        set_state(env, q, toy, opening, element, actions)
        env._task_observations(env.obs, env.critic)
        obs = env.get_observations()
        body_q = sim.body_poses().astype(np.float64)
        lower, upper = sim.joint_limits()
        joint_q, joint_qd = sim.state_0.joint_q.numpy(), sim.state_0.joint_qd.numpy()
        for w in range(env.num_envs):
            for k, name in enumerate(env.subtask_names):
                agent = int(env.subtask_agent[w, k])
                own = np.arange(agent * d, agent * d + d)
                palm = body_q[w, sim.robots[agent].palm_body]
                expected = [palm[:3], quat_to_matrix(palm[3:]).ravel(),
                            2 * (joint_q[sim._robot_coords[w, own]] - lower[own]) / (upper[own] - lower[own]) - 1,
                            joint_qd[sim._robot_dofs[w, own]], body_q[w, env.layout.toy_body, :3]]
                if k == 1:
                    handle_p, handle_r = handle(env, w)
                    expected += [handle_p, handle_r.ravel()]
                expected += [[2 * opening[w] / DRAWER_TRAVEL - 1], actions[w, own]]
                np.testing.assert_allclose(obs[name]["policy"][w].numpy(), np.concatenate(expected), atol=3e-5)


def reference_rewards(env, w, k):
    sim, cfg, layout = env.sim, env.task, env.layout
    agent = int(env.subtask_agent[w, k])
    body_q = sim.body_poses().astype(np.float64)[w]
    toy = body_q[layout.toy_body, :3]
    rows = slice((w * 2 + agent) * 4, (w * 2 + agent) * 4 + 4)
    matrix = np.linalg.norm(env.tip_sensor.force_matrix.numpy()[rows], axis=-1) > cfg.contact_threshold
    touching = np.linalg.norm(env.tip_sensor.total_force.numpy()[rows], axis=-1) > cfg.contact_threshold
    on_toy, on_tray = matrix[:, layout.toy_column], matrix[:, layout.tray_column]
    goal = env.cabinet_pose.numpy()[w, :3] + cfg.goal_offset
    start = env.initial_p.numpy()[w, 0]
    inside = bool(env.in_drawer.numpy()[w])
    opening = max(sim.state_0.joint_q.numpy()[w * sim.coords_per_world + env.cabinet.joints["slide"].coord], 0.0)
    values = dict.fromkeys(env.term_names, 0.0)
    tips = env.tips.numpy()[4 * agent:4 * agent + 4]
    if k == 0:
        values["reach"] = 1.0 / np.mean([1, 1, 1, 1.5] * np.linalg.norm(toy - body_q[tips, :3], axis=1))
        if on_toy[3] and on_toy[:3].any():
            top = goal[2] + 0.05
            values["lift"] = 0.0 if toy[2] >= top else float(np.clip((toy[2] - start[2]) / (top - start[2]), 0, 1))
            if toy[2] > goal[2] - 0.05:
                values["to_goal"] = max(np.linalg.norm(goal - start) - np.linalg.norm(goal - toy), 0.0)
        if inside:
            values["in_drawer"] = 1.0
            palm = body_q[sim.robots[agent].palm_body, :3]
            values["retreat"] = 1.0 / (np.linalg.norm(palm - layout.retreat.numpy()[agent]) + 1e-6)
        values["collision"] = float((touching & ~on_toy).any())
    else:
        handle_p, _ = handle(env, w)
        values["reach_handle"] = 2.0 / (np.linalg.norm(handle_p - body_q[tips[0], :3]) +
                                        np.linalg.norm(handle_p - body_q[tips[1], :3]))
        if on_tray.any():
            values["open"] = DRAWER_TRAVEL if inside else opening
            values["close"] = 10.0 * (DRAWER_TRAVEL - opening) if inside else 0.0
        values["collision"] = float((touching & ~on_tray).any())
    values["success"] = float(env.success.numpy()[w])
    hand = np.arange(agent * 22 + 6, agent * 22 + 22)
    qi, vi = sim._robot_coords[w, hand], sim._robot_dofs[w, hand]
    q, qd = sim.state_0.joint_q.numpy()[qi], sim.state_0.joint_qd.numpy()[vi]
    torque = sim.model.joint_target_ke.numpy()[vi] * (sim.control.joint_target_q.numpy()[qi] - q) - \
        sim.model.joint_target_kd.numpy()[vi] * qd
    values["energy"] = np.abs(torque * qd).sum()
    return env._task_weights(env.curriculum_stage)[k] * np.array([values[t] for t in env.term_names])


def test_rewards_match_the_numpy_reference(env):
    """Random states, fingertip forces injected (grasping the toy, on the handle, touching other
    things, nothing), the toy in the drawer or not, in plain and mirrored worlds."""
    n = env.num_envs
    for seed in range(3):
        q, toy, opening, element, actions = random_state(env, 20 + seed)
        set_state(env, q, toy, opening, element, actions)
        env.initial_p.assign(np.column_stack([toy[:, :2], np.full(n, TOY_REST)])[:, None].astype(np.float32))
        env.sim.step(torch.as_tensor(actions, dtype=torch.float32))
        matrix = RNG.choice([0.0, 2.0], size=(4 * n * 2, 2, 1)) * np.array([0.0, 0.0, 1.0])
        env.tip_sensor.force_matrix.assign(matrix.astype(np.float32))
        env.tip_sensor.total_force.assign((matrix.sum(axis=1) + RNG.choice([0.0, 2.0], size=(4 * n * 2, 1))
                                           * [1.0, 0.0, 0.0]).astype(np.float32))
        env._task_evaluate()
        terms = env._terms_t.numpy()
        for w in range(n):
            for k in range(env.num_subtasks):
                np.testing.assert_allclose(terms[w, k], reference_rewards(env, w, k), rtol=1e-4, atol=1e-4)


def drawer_terms(env, opening, pressing, toy_in_tray=False):
    """The drawer arm's weighted terms in world 0 (unmirrored: the left arm) with the drawer opened
    ``opening``, the fingertips ``pressing`` (0 index, 1 middle, 2 ring, 3 thumb) on it with 5 N,
    and the toy let go in the tray or on the table in front of the cabinet."""
    n = env.num_envs
    q = np.tile(env.start_pose.numpy(), (n, 1))
    toy = env.cabinet_pose.numpy()[:, :3] + [-0.4, 0.0, -0.08]
    set_state(env, q, toy, np.full(n, opening), np.zeros(n, int), np.zeros((n, 44)))
    if toy_in_tray:
        tray = env.sim.body_poses()[:, env.cabinet.bodies["tray"], :3].astype(np.float64)
        set_state(env, q, tray + [0.0, 0.0, -0.05], np.full(n, opening), np.zeros(n, int), np.zeros((n, 44)))
    forces = np.zeros((n, 2, 4, 2, 3))
    forces[:, 1, list(pressing), env.layout.tray_column, 0] = 5.0
    env.tip_sensor.force_matrix.assign(forces.reshape(-1, 2, 3).astype(np.float32))
    env.tip_sensor.total_force.assign(forces.sum(axis=3).reshape(-1, 3).astype(np.float32))
    env._task_evaluate()
    assert bool(env.in_drawer.numpy()[0]) == toy_in_tray
    return dict(zip(env.term_names, env._terms_t.numpy()[0, 1]))


def test_the_drawer_arm_is_paid_for_opening_and_closing_with_any_fingertip_on_the_drawer(env):
    """The release gated both terms on the index fingertip alone. The scripted hook pulls the bar
    with the middle and ring fingertips (100-270 N) while the index is off it on 17 of the 18 steps of
    its pull and hold, so they earned nothing; any fingertip on the drawer counts now. A drawer pressed
    against its closed stop (a few mm past it) pays nothing rather than a penalty for the touch."""
    weight = env.task.rewards
    np.testing.assert_allclose(drawer_terms(env, 0.12, (1, 2))["open"], weight.open * 0.12, rtol=1e-4)
    assert drawer_terms(env, 0.12, ())["open"] == 0.0
    assert drawer_terms(env, -0.003, (0,))["open"] == 0.0
    terms = drawer_terms(env, 0.05, (2,), toy_in_tray=True)
    np.testing.assert_allclose(terms["open"], weight.open * DRAWER_TRAVEL, rtol=1e-4)
    np.testing.assert_allclose(terms["close"], weight.close * 10.0 * (DRAWER_TRAVEL - 0.05), rtol=1e-4)


def test_the_cabinet_stands_on_the_drawer_arms_side_and_the_drawer_starts_closed():
    env = DrawerInsertEnv(DrawerInsertConfig(env=EnvConfig(num_envs=16, seed=5, curriculum_stage=10)))
    slide = env.cabinet.joints["slide"].coord
    for _ in range(2):
        joint_q = env.sim.state_0.joint_q.numpy()
        joint_q[np.arange(16) * env.sim.coords_per_world + slide] = 0.2  # leave every drawer open
        env.sim.state_0.joint_q.assign(joint_q)
        env.reset()
        carcass = env.sim.body_poses()[:, env.cabinet.bodies["carcass"], :3]
        drawer_arm_y = np.where(env._element_t.numpy() == 1, -1.0, 1.0)  # the left arm (y > 0) unmirrored
        assert np.all(carcass[:, 1] * drawer_arm_y > 0.05) and np.all(np.abs(carcass[:, 0] - 0.40) <= 0.04 + 1e-6)
        np.testing.assert_allclose(carcass, env.cabinet_pose.numpy()[:, :3], atol=1e-5)
        np.testing.assert_array_equal(env.sim.state_0.joint_q.numpy()[np.arange(16) * env.sim.coords_per_world
                                                                       + slide], 0.0)


def test_the_drawer_slides_open_when_pulled_and_stays(env):
    """A 3 N pull on the tray for half a second (towards the arms, env -x) opens the drawer; let go,
    its dry friction holds it open (there is no spring to close it)."""
    env.reset()
    sim = env.sim
    tray = env.cabinet.bodies["tray"]
    slide = env.cabinet.joints["slide"].coord
    for step in range(40):
        body_f = sim.state_0.body_f.numpy()
        body_f[tray] = [-3.0, 0.0, 0.0, 0.0, 0.0, 0.0] if step < 10 else 0.0
        sim.state_0.body_f.assign(body_f)
        sim.state_1.body_f.assign(body_f)
        sim.step(np.zeros((env.num_envs, env.num_actions)))
        if step == 19:
            pulled = sim.state_0.joint_q.numpy()[slide]
    held = sim.state_0.joint_q.numpy()[slide]
    assert pulled > 0.1 and abs(held - pulled) < 0.02, (pulled, held)


def test_success_needs_the_toy_let_go_in_the_closed_drawer_for_twenty_steps(env):
    n = env.num_envs
    q = np.tile(np.clip(env.sim.default_q, *env.sim.joint_limits()), (n, 1))
    tray = env.cabinet_pose.numpy()[:, :3]
    inside = tray + [0.0, 0.0, -0.06]
    on_top = tray + [0.0, 0.0, 0.125]  # within the release's 0.2 m of the tray, on the closed cabinet
    for toy, opening, succeeds in ((inside, np.zeros(n), True), (inside, np.full(n, 0.15), False),
                                   (tray + [-0.4, 0.0, 0.0], np.zeros(n), False), (on_top, np.zeros(n), False)):
        set_state(env, q, toy, opening, np.zeros(n, int), np.zeros((n, 44)))
        env.episode_length.zero_()
        env.success_steps.zero_()
        env.tip_sensor.force_matrix.zero_()
        for step in range(1, env.task.hold_steps + 1):
            env._task_evaluate()
        assert bool(env.success.numpy().all()) == succeeds and bool(env.terminated.numpy().all()) == succeeds


# The fast physics the GPU configs train on (tests/physics.py) drops the toy: it creeps out of the
# grasp as the arm lifts it; with the solver at 8 / 4 instead of 4 / 2 it holds (issue #30). Strict,
# so that a fixed script shows here.
TOY_SLIPS_ON_FAST = pytest.mark.xfail(strict=True, reason="the toy creeps out of the grasp on the fast physics")


def insert_the_toy(seed, stage, mirrored, episode_length, physics="default"):
    """The scripted solution in one world (``mirrored``: of the mirror element, the left arm placing
    the toy) on ``physics`` (a PHYSICS key); returns the step it succeeded at (None if it did not)
    and, per step, both arms' phases, the toy's position, the drawer's opening and the weighted reward
    terms; where it succeeded, finishing pays more than holding the toy in the open drawer would
    (tests/holding.py)."""
    env = DrawerInsertEnv(DrawerInsertConfig(env=EnvConfig(
        num_envs=1, seed=seed, mirror_probability=float(mirrored), curriculum_stage=stage,
        episode_length=episode_length, sim=PHYSICS[physics])))
    env.reset()
    planner = Simulation(SimConfig(scene=env.scene, num_worlds=1))
    slide = env.cabinet.joints["slide"].coord
    succeeded, trace = follow_plans(scripted_solution(env, 0, planner), lambda e: (
        e.sim.body_poses()[0, e.layout.toy_body, :3].round(3).tolist(),
        round(float(e.sim.state_0.joint_q.numpy()[slide]), 3), e.terms.numpy()[0].copy()))
    if succeeded is not None:
        assert_finishing_outweighs_holding(env, [paid for _, (*_, paid) in trace])
    return succeeded, trace


@pytest.mark.parametrize("physics", ["default", pytest.param("fast", marks=[pytest.mark.slow, TOY_SLIPS_ON_FAST])])
@pytest.mark.parametrize("mirrored", [False, pytest.param(True, marks=pytest.mark.slow)])  # mirrored: the slow run's
def test_a_scripted_hook_pull_drop_and_push_puts_the_toy_in_the_closed_drawer(mirrored, physics):
    """Solvable through the policy's action interface: one hand hooks its fingers behind the handle
    bar and pulls the drawer 0.15 m open, the other carries the toy over it and lets go, and once
    the toy lies in the tray the first pushes the drawer shut; the toy then stays let go in the closed
    drawer for the 20 steps success needs. Done one motion at a time (a policy overlaps them), it
    succeeds at step 99 of the episode's 100 on the default physics (98 from the mirrored start): no
    margin. On the fast physics (the box-box primitive, GJK and the solver capped) the toy slips
    out of the grasp during the lift and the episode ends without success (marked xfail)."""
    succeeded, trace = insert_the_toy(seed=0, stage=0, mirrored=mirrored,
                                      episode_length=DrawerInsertConfig().env.episode_length, physics=physics)
    assert succeeded is not None, trace[-1]
