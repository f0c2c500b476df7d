"""Threading's kernels against NumPy references, its goals under the group element, its success rule,
and a scripted solution."""

import numpy as np
import pytest
import torch

from symdex.sim.simulation import CAPACITY_OVERFLOWS, SimConfig, Simulation
from symdex.sim.symmetry import rotation_matrices as quat_to_matrix
from symdex.tasks.base import EnvConfig
from symdex.tasks.observations import PALM_SURFACE_POINT
from symdex.tasks.scripting import follow_plans, palm_down, solve_palm_ik, turn_about
from symdex.tasks.threading import HOUSING_IN_PALM, ThreadingConfig, ThreadingEnv
from symdex.tasks.threading.scene import CUBE_REST, DRILL_REST, HOUSING, PIN_TIP
from symdex.tasks.threading.script import CUBE_IN_GRASP, GRASP_YAW, scripted_solution
from holding import assert_finishing_outweighs_holding
from physics import task_physics
from world_state import angle, matrix_to_quat, random_quat, write_worlds

H = np.diag([1.0, -1.0, 1.0])
PHYSICS = task_physics("threading")


@pytest.fixture(scope="module")
def env() -> ThreadingEnv:
    return ThreadingEnv(ThreadingConfig(env=EnvConfig(num_envs=4, seed=3)))


def set_state(env, q, poses, element, actions):
    """Robot joints, the cube's and the drill's poses (position, quaternion x y z w), elements."""
    sim, n = env.sim, env.num_envs
    joint_q = sim.state_0.joint_q.numpy()
    for w in range(n):
        for i, obj in enumerate(env.objects.objects):
            c = w * sim.coords_per_world + obj.coord
            joint_q[c:c + 7] = poses[w, i]
    write_worlds(env, q, joint_q, element, actions)


def random_state(env, seed, near=False):
    """Random robots and object poses; ``near`` puts the cube at its goal height and the drill's pin
    tip within a few centimetres of the cube, so that the pin-to-hole and success terms pay."""
    rng = np.random.default_rng(seed)
    n = env.num_envs
    lower, upper = env.sim.joint_limits()
    q = rng.uniform(np.maximum(lower, -np.pi), np.minimum(upper, np.pi), (n, env.num_actions))
    poses = np.zeros((n, 2, 7))
    for w in range(n):
        cube = rng.uniform([-0.1, -0.3, 0.05], [0.2, 0.3, 0.4])
        drill_q = random_quat(rng)
        drill = rng.uniform([-0.1, -0.3, 0.05], [0.2, 0.3, 0.4])
        if near:
            cube[2] = rng.uniform(0.26, 0.35)
            drill = cube - quat_to_matrix(drill_q) @ PIN_TIP + rng.uniform(-0.04, 0.04, 3)
        poses[w, 0] = [*cube, *random_quat(rng)]
        poses[w, 1] = [*drill, *drill_q]
    return q, poses, np.array([0, 1, 1, 0]), rng.uniform(-1, 1, (n, env.num_actions))


def test_observations_match_the_numpy_reference(env):
    d, sim = env.agent_action_dim, env.sim
    q, poses, element, actions = random_state(env, 1)
    set_state(env, q, poses, element, actions)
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
            cube, drill = body_q[w, env.layout.cube_body], body_q[w, env.layout.drill_body]
            expected = np.concatenate([
                palm[:3], quat_to_matrix(palm[3:]).ravel(),
                2 * (joint_q[sim._robot_coords[w, own]] - lower[own]) / (upper[own] - lower[own]) - 1,
                joint_qd[sim._robot_dofs[w, own]], cube[:3], quat_to_matrix(cube[3:]).ravel(), drill[:3],
                quat_to_matrix(drill[3:]).ravel(), actions[w, own]])
            np.testing.assert_allclose(obs[name]["policy"][w].numpy(), expected, atol=3e-5)


def test_goals_are_moved_by_the_group_element(env):
    """The untransformed goals are the release's; the mirror moves them to y -> -y and conjugates
    their orientations (the cube's hole axis +y -> -y, the drill's pin -y -> +y)."""
    for goals, position, axis in ((env.cube_goal.numpy(), (0.0, -0.15, 0.30), 2), (env.drill_goal.numpy(),
                                                                                   (0.0, 0.05, 0.23), 0)):
        np.testing.assert_allclose(goals[0, :3], position, atol=1e-6)
        np.testing.assert_allclose(goals[1, :3], H @ position, atol=1e-6)
        plain, mirrored = quat_to_matrix(goals[0, 3:]), quat_to_matrix(goals[1, 3:])
        np.testing.assert_allclose(mirrored, H @ plain @ H, atol=1e-6)
    np.testing.assert_allclose(quat_to_matrix(env.cube_goal.numpy()[0, 3:])[:, 2], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(quat_to_matrix(env.drill_goal.numpy()[0, 3:]) @ [-1, 0, 0], [0, -1, 0], atol=1e-6)


def reference_rewards(env, w, k):
    sim, cfg, layout = env.sim, env.task, env.layout
    agent = int(env.subtask_agent[w, k])
    body_q = sim.body_poses().astype(np.float64)[w]
    cube, drill = body_q[layout.cube_body], body_q[layout.drill_body]
    cube_r, drill_r = quat_to_matrix(cube[3:]), quat_to_matrix(drill[3:])
    rows = slice((w * 2 + agent) * 4, (w * 2 + agent) * 4 + 4)
    forces = np.linalg.norm(env.tip_sensor.force_matrix.numpy()[rows], axis=-1) > cfg.contact_threshold
    touching = np.linalg.norm(env.tip_sensor.total_force.numpy()[rows], axis=-1) > cfg.contact_threshold
    g = int(env.element.numpy()[w])
    tips = env.tips.numpy()[4 * agent:4 * agent + 4]
    values = dict.fromkeys(env.term_names, 0.0)
    start = env.initial_p.numpy()[w]

    def reach(p):
        return 1.0 / np.mean([1, 1, 1, 1.5] * np.linalg.norm(p - body_q[tips, :3], axis=1))

    def progress(goal, start, p):
        return max(np.linalg.norm(goal - start) - np.linalg.norm(goal - p), 0.0)

    if k == 0:
        goal = env.cube_goal.numpy()[g]
        on = forces[:, layout.cube_column]
        values["reach_cube"] = reach(cube[:3])
        if on[3] and on[:3].any():
            top = goal[2] + 0.05
            values["lift_cube"] = 0.0 if cube[2] >= top else float(np.clip((cube[2] - start[0, 2]) / (top - start[0, 2]),
                                                                           0, 1))
            if cube[2] > cfg.lifted[0] - 0.05:
                values["cube_to_goal"] = progress(goal[:3], start[0], cube[:3])
            if np.linalg.norm(cube[:3] - goal[:3]) < cfg.goal_gate:
                values["cube_axis"] = np.sqrt(2) * max(cube_r[:, 2] @ quat_to_matrix(goal[3:])[:, 2], 0.0)
        values["collision"] = float((touching & ~on).any())
    else:
        goal = env.drill_goal.numpy()[g]
        goal_r = quat_to_matrix(goal[3:])
        on = forces[:, layout.drill_column]
        palm = body_q[sim.robots[agent].palm_body]
        palm_r = quat_to_matrix(palm[3:])
        frame = drill_r @ env.layout.grasp_frame.numpy()[agent]
        values["palm_to_drill"] = -np.linalg.norm(palm[:3] + palm_r @ PALM_SURFACE_POINT
                                                  - (drill[:3] + drill_r @ env.layout.grasp_point.numpy()[agent]))
        values["palm_to_drill_rotation"] = -angle(palm_r, frame)
        values["reach_drill"] = reach(drill[:3] + drill_r @ np.asarray(HOUSING))
        if on[3] and on[:3].any() and drill_r[:, 2] @ goal_r[:, 2] > 0.75:
            values["drill_to_goal"] = progress(goal[:3], start[1], drill[:3])
        if drill[2] > 0.13:
            values["drill_orientation"] = 1.0 / max(angle(drill_r, goal_r), 0.1)
        values["collision"] = float((touching & ~on).any())
    if cube[2] > cfg.lifted[0] and drill[2] > cfg.lifted[1]:
        values["pin_to_hole"] = max(0.1 - np.linalg.norm(drill[:3] + drill_r @ PIN_TIP - cube[:3]), 0.0)
    values["success"] = float(env.success.numpy()[w])
    hand = np.arange(agent * 22 + 6, agent * 22 + 22)
    qi, vi = sim._robot_coords[w, hand], sim._robot_dofs[w, hand]
    qv, qd = sim.state_0.joint_q.numpy()[qi], sim.state_0.joint_qd.numpy()[vi]
    torque = sim.model.joint_target_ke.numpy()[vi] * (sim.control.joint_target_q.numpy()[qi] - qv) - \
        sim.model.joint_target_kd.numpy()[vi] * qd
    values["energy"] = np.abs(torque * qd).sum()
    return env._task_weights(env.curriculum_stage)[k] * np.array([values[t] for t in env.term_names])


@pytest.mark.parametrize("near", [False, True])
def test_rewards_match_the_numpy_reference(env, near):
    rng = np.random.default_rng(9)
    n = env.num_envs
    for seed in range(2):
        q, poses, element, actions = random_state(env, 30 + seed, near)
        set_state(env, q, poses, element, actions)
        env.initial_p.assign(poses[:, :, :3].astype(np.float32))
        env.sim.step(torch.as_tensor(actions, dtype=torch.float32))
        matrix = rng.choice([0.0, 2.0], size=(4 * n * 2, 2, 1)) * np.array([0.0, 0.0, 1.0])
        env.tip_sensor.force_matrix.assign(matrix.astype(np.float32))
        env.tip_sensor.total_force.assign((matrix.sum(axis=1) + rng.choice([0.0, 2.0], size=(4 * n * 2, 1))
                                           * [1.0, 0.0, 0.0]).astype(np.float32))
        env.success_steps.zero_()
        env._task_evaluate()
        terms = env._terms_t.numpy()
        for w in range(n):
            for k in range(env.num_subtasks):
                np.testing.assert_allclose(terms[w, k], reference_rewards(env, w, k), rtol=1e-4, atol=1e-4)


def test_success_needs_the_pin_in_the_hole_up_in_the_air_for_twenty_steps(env):
    n = env.num_envs
    q = np.tile(np.clip(env.sim.default_q, *env.sim.joint_limits()), (n, 1))
    level = np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])  # pin towards -y
    for cube_z, offset, succeeds in ((0.3, 0.0, True), (0.15, 0.0, False), (0.3, 0.05, False)):
        cube = np.array([0.0, -0.15, cube_z])
        drill = cube - quat_to_matrix(level) @ PIN_TIP + [0.0, offset, 0.0]
        poses = np.tile(np.concatenate([[*cube, 0, 0, 0, 1], [*drill, *level]]).reshape(2, 7), (n, 1, 1))
        set_state(env, q, poses, np.zeros(n, int), np.zeros((n, 44)))
        env.episode_length.zero_()
        env.success_steps.zero_()
        for step in range(1, env.task.hold_steps + 1):
            env._task_evaluate()
            assert bool(env.success.numpy().all()) == (succeeds and step == env.task.hold_steps)
        assert bool(env.terminated.numpy().all()) == succeeds


def test_the_pin_in_the_hole_pays_with_the_drill_pitched_up_under_its_goal_height(env):
    """The scripted solution's threaded state: the cube 1.5 cm under its goal, the pinched drill
    pitched up 9 degrees with its pin tip 2 cm into the hole and its origin under 0.20 m (the
    release's drill height for this term, which paid nothing here and 41 a step a centimetre further
    out); the term pays 500 x (0.1 - 0.02) to both subtasks, in a plain and a mirrored world."""
    n = env.num_envs
    q = np.tile(np.clip(env.sim.default_q, *env.sim.joint_limits()), (n, 1))
    cube = np.array([0.0, -0.15, 0.285])
    pitched = turn_about([1.0, 0.0, 0.0], -0.15) @ quat_to_matrix(np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]))
    drill = cube + [0.0, 0.02, 0.0] - pitched @ PIN_TIP
    assert 0.15 < drill[2] < 0.20
    element = np.array([0, 1, 1, 0])
    poses = np.zeros((n, 2, 7))
    for w in range(n):
        view = H if element[w] else np.eye(3)
        poses[w, 0] = [*(view @ cube), 0.0, 0.0, 0.0, 1.0]
        poses[w, 1] = [*(view @ drill), *matrix_to_quat(view @ pitched @ view)]
    set_state(env, q, poses, element, np.zeros((n, env.num_actions)))
    env.success_steps.zero_()
    env._task_evaluate()
    np.testing.assert_allclose(env._terms_t.numpy()[:, :, env.term_names.index("pin_to_hole")], 40.0, atol=0.05)


def test_the_cube_and_the_drill_rest_where_they_start():
    env = ThreadingEnv(ThreadingConfig(env=EnvConfig(num_envs=4, seed=6, curriculum_stage=10)))
    start = env.sim.body_poses()[:, [env.layout.cube_body, env.layout.drill_body]].copy()
    for _ in range(20):
        env.step(torch.zeros(4, env.num_actions))
    now = env.sim.body_poses()[:, [env.layout.cube_body, env.layout.drill_body]]
    assert np.abs(now[..., :3] - start[..., :3]).max() < 5e-3  # pushes of 0.5 N at most


def test_each_hand_starts_over_its_grasp():
    """At reset each palm is face down over its top grasp of its object's nominal pose (the cube
    arm's 9.75 cm over it and 1.5 cm back towards the wrist, the drill arm's 7 cm over), the drill
    arm's the mirror image of the right arm's over the mirrored drill."""
    env = ThreadingEnv(ThreadingConfig(env=EnvConfig(num_envs=1, mirror_probability=0.0)))
    env.reset()
    poses = env.sim.body_poses()[0].astype(np.float64)
    cube, drill = poses[env.layout.cube_body], poses[env.layout.drill_body]
    rotation = palm_down(GRASP_YAW)
    housing = H @ (drill[:3] + quat_to_matrix(drill[3:]) @ HOUSING)
    for arm, (at, grasp, over, view) in enumerate(((cube[:3], CUBE_IN_GRASP, [0.015, 0.0, 0.0975], np.eye(3)),
                                                  (housing, np.asarray(HOUSING_IN_PALM), [0.0, 0.0, 0.07], H))):
        palm = poses[env.sim.robots[arm].palm_body]
        np.testing.assert_allclose(view @ palm[:3], at + over - rotation @ grasp, atol=2e-3)
        np.testing.assert_allclose(view @ quat_to_matrix(palm[3:]) @ view, rotation, atol=2e-3)


def test_the_drill_arms_palm_terms_measure_from_the_top_grasp_it_starts_over():
    """The drill arm's palm terms pay nothing with the palm at the scripted top grasp of the housing
    (face down, fingers along -x, the pinch round the housing) and charge 0.07 (metres) and no
    rotation at reset, 7 cm over it: each step down towards the grasp pays, and its fingertips'
    reach term pays more at the grasp (0.113, their weighted mean 8.8 cm from the housing's centre)
    than at reset (0.072). In a plain and a mirrored world. (They measured from the release's frame
    on the handle and the drill's origin, which charged 0.26 m and pi rad at reset and 0.19 m and pi
    rad, the most a rotation can be off, at the grasp, where the reach term paid 0.072.)"""
    env = ThreadingEnv(ThreadingConfig(env=EnvConfig(num_envs=2)))
    mirror = env.symmetry.joints(1)
    start = env.start_pose.numpy().astype(np.float64)
    drill = np.array([0.15, 0.20, DRILL_REST])
    quarter = np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])
    mirrored_r = H @ quat_to_matrix(quarter) @ H
    # The right arm holds the drill in a mirrored world: its grasp of the mirrored housing, by IK.
    housing = H @ drill + mirrored_r @ np.asarray(HOUSING)
    rotation = palm_down(GRASP_YAW)
    grasp = solve_palm_ik(env.sim, housing - rotation @ np.asarray(HOUSING_IN_PALM), rotation, mirror.apply(start))
    poses = np.zeros((2, 2, 7))
    poses[:, 0] = [0.10, -0.30, CUBE_REST, -np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]
    poses[1, 0, :3] = H @ poses[1, 0, :3]
    poses[1, 0, 3:] = [np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]
    poses[0, 1] = [*drill, *quarter]
    poses[1, 1] = [*(H @ drill), *matrix_to_quat(mirrored_r)]
    distance, rotation_term, reach = (env.term_names.index(t) for t in ("palm_to_drill", "palm_to_drill_rotation",
                                                                         "reach_drill"))
    reached = []
    for q, paid in ((np.stack([mirror.apply(grasp), grasp]), 0.0), (np.stack([start, mirror.apply(start)]), -0.07)):
        set_state(env, q, poses, np.array([0, 1]), np.zeros((2, env.num_actions)))
        env.tip_sensor.force_matrix.zero_()
        env.tip_sensor.total_force.zero_()
        env._task_evaluate()
        terms = env._terms_t.numpy()[:, 1]
        np.testing.assert_allclose(terms[:, distance], paid, atol=3e-3)
        np.testing.assert_allclose(terms[:, rotation_term], 0.0, atol=3e-3)
        reached.append(terms[:, reach].copy())
    assert np.all(reached[0] > 0.1) and np.all(reached[0] > reached[1] + 0.03), reached


def thread_the_pin(mirrored, physics="default"):
    """The scripted solution in one world (``mirrored``: of the mirror element, the left arm holding
    the cube) on ``physics`` (a PHYSICS key); returns the step it succeeded at (None if it did not)
    and, per step, both arms' phases, the pin tip's distance from the cube's centre and the env's
    count of steps threaded and the weighted reward terms; where it succeeded, finishing pays more
    than holding the pin at the hole unfinished would (tests/holding.py). The simulation keeps every
    contact and constraint row on the way: a world as crowded as this one's would overflow the
    capacities the GPU's 4096 worlds pool, as the synchronised starts of an evaluation make them."""
    env = ThreadingEnv(ThreadingConfig(env=EnvConfig(num_envs=1, mirror_probability=float(mirrored),
                                                     sim=PHYSICS[physics])))
    env.reset()
    planner = Simulation(SimConfig(scene=env.scene, num_worlds=1))

    def pin_distance(e):
        poses = e.sim.body_poses()[0].astype(np.float64)
        cube, drill = poses[e.layout.cube_body], poses[e.layout.drill_body]
        return float(np.linalg.norm(drill[:3] + quat_to_matrix(drill[3:]) @ np.asarray(PIN_TIP) - cube[:3]))

    dropped = []

    def on_step(e):
        if e.sim.step_overflow.numpy()[0] & CAPACITY_OVERFLOWS:
            dropped.append(int(e.episode_length.numpy()[0]))
        return round(pin_distance(e), 3), int(e.success_steps.numpy()[0]), e.terms.numpy()[0].copy()

    succeeded, trace = follow_plans(scripted_solution(env, 0, planner), on_step)
    assert not dropped, f"contacts or constraint rows dropped at steps {dropped}"
    if succeeded is not None:
        assert_finishing_outweighs_holding(env, [paid for _, (*_, paid) in trace])
    return succeeded, trace


@pytest.mark.parametrize("physics", ["default", pytest.param("fast", marks=pytest.mark.slow)])
@pytest.mark.parametrize("mirrored", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_a_scripted_pick_and_servo_threads_the_pin_into_the_hole(mirrored, physics):
    """Solvable through the policy's action interface: each hand pinches its object from above
    (index finger and thumb), the cube's carries it to the cube goal, the drill's brings the pin
    tip in front of the hole and then, servoing on both objects' poses, lines it up with the hole
    and pushes it 3 cm in, where it stays the 20 steps success needs, the cube up in the air
    (success at step 83 of 100 from the original start, 85 from the mirrored one; 90 and 91 on the
    box-box primitive collider, native_ccd off) and on the fast physics configs/threading.toml trains on.
    At 1/60 s substeps it fails: MuJoCo raises the contacts' time constant to twice the step there
    (0.033 s, not the scene's 0.02 s) and the drill turns out of the two-finger pinch as it is carried."""
    succeeded, trace = thread_the_pin(mirrored, physics)
    assert succeeded is not None, trace[-25:]
