"""Bowl-stir's kernels against NumPy references, its goals and ball starts under the group element,
its success rule, the balls resting in the bowl, and a scripted solution through the action interface."""

import newton
import numpy as np
import pytest
import torch

from symdex.sim.simulation import CAPACITY_OVERFLOWS, SimConfig, Simulation
from symdex.sim.symmetry import rotation_matrices as quat_to_matrix
from symdex.tasks.base import EnvConfig
from symdex.tasks.bowl_stir import BALL_REST, BOWL_INNER, BOWL_REST, PUSH_STANCE, BowlStirConfig, BowlStirEnv
from symdex.tasks.bowl_stir.scene import STIR_BALL_RADIUS, STIR_BALL_RING
from symdex.tasks.bowl_stir.script import pushing_palm, scripted_solution
from symdex.tasks.observations import PALM_SURFACE_POINT
from symdex.tasks.scripting import follow_plans, palm_rotation, solve_palm_ik
from physics import task_physics
from world_state import angle, random_quat

H = np.diag([1.0, -1.0, 1.0])
PHYSICS = task_physics("bowl_stir")


@pytest.fixture(scope="module")
def env() -> BowlStirEnv:
    return BowlStirEnv(BowlStirConfig(env=EnvConfig(num_envs=4, seed=3)))


def bodies(env):
    """World-local bodies in state order: whisk, bowl, ball 0-2."""
    return [env.layout.whisk_body, env.layout.bowl_body, *env.layout.ball_body.numpy()]


def set_state(env, q, poses, velocities, element, actions):
    """Robot joints, the five objects' poses (position, quaternion x y z w) and linear velocities,
    group elements; then FK."""
    sim, n = env.sim, env.num_envs
    joint_q, joint_qd = sim.state_0.joint_q.numpy(), sim.state_0.joint_qd.numpy()
    joint_q[sim._robot_coords] = q
    objects = [*env.objects.objects, *env.balls.objects]
    for w in range(n):
        for i, obj in enumerate(objects):
            c, d = w * sim.coords_per_world + obj.coord, w * sim.dofs_per_world + obj.dof
            joint_q[c:c + 7] = poses[w, i]
            joint_qd[d:d + 6] = [*velocities[w, i], 0.0, 0.0, 0.0]
    sim.state_0.joint_q.assign(joint_q)
    sim.state_0.joint_qd.assign(joint_qd)
    sim.control.joint_target_q.assign(joint_q)
    sim.command.assign(q.astype(np.float32))
    env.element.assign(np.asarray(element, np.int32))
    env.subtask_agent_wp.assign(np.where(np.asarray(element)[:, None] == 1, [[1, 0]], [[0, 1]]).astype(np.int32))
    env.last_actions.assign(actions.astype(np.float32))
    robot_qd = joint_qd[sim._robot_dofs]
    sim._reset_q.assign(q.astype(np.float32))
    sim._reset_qd.assign(robot_qd.astype(np.float32))
    sim._reset_mask.assign(np.append(np.ones(n, bool), False))
    newton.eval_fk(sim.model, sim.state_0.joint_q, sim.state_0.joint_qd, sim.state_0)


def random_state(env, seed, stirring=False):
    """Random robots, objects and velocities in plain and mirrored worlds; ``stirring`` puts the bowl
    near its goal, upright, with the balls in it (or one thrown out), and the whisk over it head
    down with its head in it (in world 1 hanging beside it), so that the gated terms pay."""
    rng = np.random.default_rng(seed)
    n = env.num_envs
    lower, upper = env.sim.joint_limits()
    q = rng.uniform(np.maximum(lower, -np.pi), np.minimum(upper, np.pi), (n, env.num_actions))
    poses = np.zeros((n, 5, 7))
    velocities = rng.uniform(-0.5, 0.5, (n, 5, 3))
    element = np.array([0, 1, 1, 0])
    for w in range(n):
        for i in range(5):
            poses[w, i] = [*rng.uniform([-0.2, -0.3, 0.0], [0.2, 0.3, 0.4]), *random_quat(rng)]
        if stirring:
            goal = H @ env.task.bowl_goal if element[w] else np.asarray(env.task.bowl_goal)
            bowl = goal + [*rng.uniform(-0.04, 0.04, 2), 0.0]
            tilt = rng.uniform(-0.1, 0.1, 2)
            poses[w, 1] = [*bowl, tilt[0] / 2, tilt[1] / 2, 0.0, 1.0]
            poses[w, 1, 3:] /= np.linalg.norm(poses[w, 1, 3:])
            whisk_tilt = rng.uniform(-0.2, 0.2, 2)
            whisk = np.array([0.0, 0.0, 0.28]) + bowl * [1, 1, 0] + rng.uniform(-0.02, 0.02, 3)
            if w == 1:  # near its goal, upright, the bowl held, but its head beside the bowl: no stir
                whisk, whisk_tilt = goal + [0.0, 0.07, 0.23], np.array([0.45, 0.0])
            poses[w, 0] = [*whisk, whisk_tilt[0] / 2, whisk_tilt[1] / 2, 0.0, 1.0]
            poses[w, 0, 3:] /= np.linalg.norm(poses[w, 0, 3:])
            for b in range(3):
                a = 2 * np.pi * b / 3
                poses[w, 2 + b, :3] = bowl + [0.06 * np.cos(a), 0.06 * np.sin(a), 0.05]
            if w == 3:
                poses[w, 4, :3] = bowl + [0.2, 0.0, 0.05]  # out of the bowl: pays no stir, no success
    return q, poses, velocities, element, rng.uniform(-1, 1, (n, env.num_actions))


def test_observation_noise_is_drawn_apart_for_each_object():
    """At the last stage each object's observed position carries its own noise (a kernel once gave
    the whisk and all three balls the same offset), of at most the configured half-width."""
    env = BowlStirEnv(BowlStirConfig(env=EnvConfig(num_envs=2, seed=5, curriculum_stage=10)))
    env.reset()
    env._task_observations(env.obs, env.critic)
    row = env.get_observations()[env.subtask_names[0]]["policy"].numpy().astype(np.float64)
    offsets = env.layouts(env.subtask_names[0])[0].offsets(env.agent_action_dim)
    body_q = env.sim.body_poses().astype(np.float64)
    bodies = [env.layout.whisk_body, *env.layout.ball_body.numpy()]
    names = ["whisk_position", "ball0_position", "ball1_position", "ball2_position"]
    limit = env.task.randomization.object_position_noise
    for w in range(env.num_envs):
        noise = np.array([row[w, offsets[n]] - body_q[w, b, :3] for n, b in zip(names, bodies)])
        assert np.abs(noise).max() <= limit + 1e-6 and np.abs(noise).max() > 0.1 * limit
        assert min(np.abs(noise[i] - noise[j]).max() for i in range(4) for j in range(i)) > 1e-4, noise


def test_observations_match_the_numpy_reference(env):
    """Both subtasks' policy rows (120 and 105) and the privileged critic terms, in plain and
    mirrored worlds, with the bowl held in some worlds."""
    d, sim = env.agent_action_dim, env.sim
    q, poses, velocities, element, actions = random_state(env, 1)
    set_state(env, q, poses, velocities, element, actions)
    hold = np.array([0, 5, 2, 9], np.int32)
    env.bowl_hold.assign(hold)
    env._task_observations(env.obs, env.critic)
    obs = env.get_observations()
    body_q = sim.body_poses().astype(np.float64)
    body_qd = sim.state_0.body_qd.numpy().reshape(env.num_envs, -1, 6).astype(np.float64)
    lower, upper = sim.joint_limits()
    joint_q, joint_qd = sim.state_0.joint_q.numpy(), sim.state_0.joint_qd.numpy()
    whisk_b, bowl_b, *balls = bodies(env)
    for w in range(env.num_envs):
        g = element[w]
        held = float(hold[w] >= env.task.bowl_hold_steps)
        friction = env.balls.params.numpy()[w, -1]
        for k, name in enumerate(env.subtask_names):
            agent = int(env.subtask_agent[w, k])
            own = np.arange(agent * d, agent * d + d)
            palm = body_q[w, sim.robots[agent].palm_body]
            arm = [palm[:3], quat_to_matrix(palm[3:]).ravel(),
                   2 * (joint_q[sim._robot_coords[w, own]] - lower[own]) / (upper[own] - lower[own]) - 1,
                   joint_qd[sim._robot_dofs[w, own]]]
            whisk, bowl = body_q[w, whisk_b], body_q[w, bowl_b]
            if name == "beater":
                goal = (H if g else np.eye(3)) @ env.task.whisk_goal
                expected = arm + [whisk[:3], quat_to_matrix(whisk[3:]).ravel()]
                for b in balls:
                    expected += [body_q[w, b, :3], body_qd[w, b, :3]]
                expected += [goal, np.eye(3).ravel(), actions[w, own]]
                privileged = [bowl[:3], body_qd[w, whisk_b, :3], body_qd[w, whisk_b, 3:],
                              [held, env.balls.params.numpy()[w, 0], friction]]
            else:
                goal = (H if g else np.eye(3)) @ env.task.bowl_goal
                expected = arm + [bowl[:3], quat_to_matrix(bowl[3:]).ravel(), body_qd[w, bowl_b, :3], goal,
                                  np.eye(3).ravel(), actions[w, own]]
                privileged = [whisk[:3], body_qd[w, bowl_b, 3:], [held, friction]]
            policy = np.concatenate(expected)
            np.testing.assert_allclose(obs[name]["policy"][w].numpy(), policy, atol=3e-5)
            np.testing.assert_allclose(obs[name]["critic"][w].numpy(), np.concatenate([policy, *privileged]),
                                       atol=3e-5)


def test_goals_lie_on_the_mirror_plane(env):
    for goals, position in ((env.whisk_goal.numpy(), env.task.whisk_goal), (env.bowl_goal.numpy(), env.task.bowl_goal)):
        np.testing.assert_allclose(goals[0, :3], position, atol=1e-6)
        np.testing.assert_allclose(goals[1, :3], H @ position, atol=1e-6)
        np.testing.assert_allclose(goals[:, 3:], [[0, 0, 0, 1]] * 2, atol=1e-6)


def in_bowl(ball, bowl_p, bowl_r):
    local = bowl_r.T @ (ball - bowl_p)
    return np.hypot(local[0], local[1]) < BOWL_INNER[0] and 0.0 < local[2] < BOWL_INNER[1]


def head_in_bowl(cfg, whisk_p, whisk_r, bowl_p, bowl_r):
    local = bowl_r.T @ (whisk_p - cfg.head_tip * whisk_r[:, 2] - bowl_p)
    return np.hypot(local[0], local[1]) < cfg.head_in_bowl[0] and local[2] < cfg.head_in_bowl[1]


def push_stance(bowl, start, goal):
    """The bowl arm's palm target: PUSH_STANCE behind and above the bowl on the line from its start
    to its goal, the palm's grasping face (x) along the line and its fingers (z) down."""
    ahead = np.append(np.asarray(goal[:2]) - start[:2], 0.0)
    ahead /= np.linalg.norm(ahead)
    return bowl - PUSH_STANCE[0] * ahead + [0.0, 0.0, PUSH_STANCE[1]], palm_rotation(ahead, [0.0, 0.0, -1.0])


def reference_rewards(env, w, k):
    sim, cfg, layout = env.sim, env.task, env.layout
    agent = int(env.subtask_agent[w, k])
    body_q = sim.body_poses().astype(np.float64)[w]
    body_qd = sim.state_0.body_qd.numpy().reshape(env.num_envs, -1, 6).astype(np.float64)[w]
    whisk_b, bowl_b, *balls = bodies(env)
    whisk, bowl = body_q[whisk_b], body_q[bowl_b]
    whisk_r, bowl_r = quat_to_matrix(whisk[3:]), quat_to_matrix(bowl[3:])
    rows = slice((w * 2 + agent) * 4, (w * 2 + agent) * 4 + 4)
    forces = np.linalg.norm(env.tip_sensor.force_matrix.numpy()[rows], axis=-1) > cfg.contact_threshold
    touching = np.linalg.norm(env.tip_sensor.total_force.numpy()[rows], axis=-1) > cfg.contact_threshold
    g = int(env.element.numpy()[w])
    tips = env.tips.numpy()[4 * agent:4 * agent + 4]
    start = env.initial_p.numpy()[w]
    values = dict.fromkeys(env.term_names, 0.0)

    def progress(goal, begin, p):
        return max(np.linalg.norm(goal - begin) - np.linalg.norm(goal - p), 0.0)

    if k == 0:
        goal = (H if g else np.eye(3)) @ cfg.whisk_goal
        on = forces[:, layout.whisk_column]
        values["reach"] = 1.0 / np.mean([1, 1, 1, 1.5] * np.linalg.norm(whisk[:3] - body_q[tips, :3], axis=1))
        near = np.linalg.norm(whisk[:3] - goal) < cfg.whisk_gate
        if on[3] and on[:3].any():
            top = goal[2] + 0.05
            values["lift"] = 0.0 if whisk[2] >= top else float(np.clip((whisk[2] - start[0, 2]) / (top - start[0, 2]),
                                                                        0, 1))
            if whisk[2] > goal[2] - 0.05:
                values["to_goal"] = progress(goal, start[0], whisk[:3])
            if near:
                values["face_down"] = np.sqrt(2) * (1.0 + whisk_r[2, 2]) / 2.0
            if near and whisk_r[2, 2] > cfg.whisk_upright[0] and env.bowl_hold.numpy()[w] >= cfg.bowl_hold_steps \
                    and head_in_bowl(cfg, whisk[:3], whisk_r, bowl[:3], bowl_r):
                speed = np.zeros(2)
                for b in balls:
                    if in_bowl(body_q[b, :3], bowl[:3], bowl_r):
                        speed += np.abs(body_qd[b, :2] - body_qd[bowl_b, :2])
                values["stir"] = np.linalg.norm(speed)
        values["collision"] = float((touching & ~on).any())
    else:
        goal = (H if g else np.eye(3)) @ cfg.bowl_goal
        palm = body_q[sim.robots[agent].palm_body]
        palm_r = quat_to_matrix(palm[3:])
        point, frame = push_stance(bowl[:3], start[1], goal)
        values["palm_to_bowl"] = -np.linalg.norm(palm[:3] + palm_r @ PALM_SURFACE_POINT - point)
        values["palm_to_bowl_rotation"] = -angle(palm_r, frame)
        if bowl_r[2, 2] > cfg.bowl_upright:
            values["bowl_to_goal"] = progress(goal, start[1], bowl[:3])
            values["bowl_at_goal"] = float(np.linalg.norm(bowl[:3] - goal) < cfg.bowl_gate[0])
        values["collision"] = float((touching & ~forces[:, layout.bowl_column]).any())
    values["success"] = float(env.success.numpy()[w])
    hand = np.arange(agent * 22 + 6, agent * 22 + 22)
    qi, vi = sim._robot_coords[w, hand], sim._robot_dofs[w, hand]
    qv, qd = sim.state_0.joint_q.numpy()[qi], sim.state_0.joint_qd.numpy()[vi]
    torque = sim.model.joint_target_ke.numpy()[vi] * (sim.control.joint_target_q.numpy()[qi] - qv) - \
        sim.model.joint_target_kd.numpy()[vi] * qd
    values["energy"] = np.abs(torque * qd).sum()
    return env._task_weights(env.curriculum_stage)[k] * np.array([values[t] for t in env.term_names])


@pytest.mark.parametrize("stirring", [False, True])
def test_rewards_match_the_numpy_reference(env, stirring):
    """Random and stirring states (the bowl held or not, a ball thrown out, the whisk's head in the
    bowl or beside it), fingertip forces injected (grasping, touching something else, nothing), plain
    and mirrored worlds."""
    rng = np.random.default_rng(9)
    n = env.num_envs
    for seed in range(2):
        q, poses, velocities, element, actions = random_state(env, 30 + seed, stirring)
        set_state(env, q, poses, velocities, element, actions)
        env.initial_p.assign(poses[:, :2, :3].astype(np.float32) - [0.0, 0.0, 0.1])
        env.sim.control.joint_target_q.assign(env.sim.state_0.joint_q.numpy() + rng.uniform(-0.1, 0.1, len(
            env.sim.state_0.joint_q.numpy())).astype(np.float32))  # PD torques for the energy
        env.bowl_hold.assign(np.array([9, 9, 0, 9], np.int32) - 1)  # the success kernel counts this step
        matrix = rng.choice([0.0, 2.0], size=(4 * n * 2, 2, 1)) * np.array([0.0, 0.0, 1.0])
        column = env.layout.whisk_column
        matrix[3::4, column] = [0.0, 0.0, 2.0]  # every thumb and index tip on the whisk: those arms grasp it
        matrix[::4, column] = [0.0, 0.0, 2.0]
        env.tip_sensor.force_matrix.assign(matrix.astype(np.float32))
        env.tip_sensor.total_force.assign((matrix.sum(axis=1) + rng.choice([0.0, 2.0], size=(4 * n * 2, 1))
                                           * [1.0, 0.0, 0.0]).astype(np.float32))
        env.success_steps.zero_()
        env._task_evaluate()
        terms = env._terms_t.numpy()
        paid = set()
        for w in range(n):
            for k in range(env.num_subtasks):
                reference = reference_rewards(env, w, k)
                np.testing.assert_allclose(terms[w, k], reference, rtol=1e-4, atol=1e-4)
                paid |= {t for t, v in zip(env.term_names, reference) if v != 0.0}
        if stirring:
            assert {"stir", "face_down", "bowl_at_goal", "to_goal"} <= paid, paid
            assert terms[1, 0, env.term_names.index("face_down")] > 0.0  # near, upright, grasped ...
            assert terms[1, 0, env.term_names.index("stir")] == 0.0  # ... but its head beside the bowl


def place_for_stirring(env, ball_out=False, whisk_offset=(0.0, 0.0, 0.0), tilt=0.0):
    """The bowl at its goal with the balls on its floor, the whisk at its goal moved by
    ``whisk_offset``, turned by ``tilt`` about x (its head towards -y for a negative tilt)."""
    n = env.num_envs
    q = np.tile(env.start_pose.numpy(), (n, 1)).astype(np.float64)
    bowl = np.array(env.task.bowl_goal)
    poses = np.zeros((n, 5, 7))
    poses[:, :, 6] = 1.0
    poses[:, 0, :3] = np.asarray(env.task.whisk_goal) + whisk_offset
    poses[:, 0, 3:] = [np.sin(tilt / 2), 0.0, 0.0, np.cos(tilt / 2)]
    poses[:, 1, :3] = bowl
    for b in range(3):
        a = 2 * np.pi * b / 3
        poses[:, 2 + b, :3] = bowl + [STIR_BALL_RING * np.cos(a), STIR_BALL_RING * np.sin(a), BALL_REST]
    if ball_out:
        poses[:, 4, :3] = bowl + [0.2, 0.0, BALL_REST]
    set_state(env, q, poses, np.zeros((n, 5, 3)), np.zeros(n, int), np.zeros((n, 44)))
    env.episode_length.zero_()
    env.success_steps.zero_()
    env.bowl_hold.zero_()


def test_the_face_down_term_pays_a_whisk_held_head_up_at_its_goal_for_turning_it_over(env):
    """The iteration-589 GPU teacher carries the whisk to within 10 cm of its goal in a grasp that
    holds it head up, its handle axis at cos -0.54 to -0.64 to the goal's (CPU, 64 sampled worlds,
    100 steps: never above 0 while near). The release's axis term, sqrt2 max(0, cos), pays that 0
    and so does every small turn from it: no gradient towards the head-down stance stirring needs.
    The term now pays sqrt2 (1 + cos) / 2, rising the whole way over, the same where the axes agree."""
    tilts = [2.6, 2.2, 1.6, 0.8, 0.0]  # about x, from head up to head down: cos -0.86 ... 1
    paid = []
    for tilt in tilts:
        place_for_stirring(env, tilt=tilt)
        matrix = np.zeros((4 * env.num_envs * 2, 2, 3))
        matrix[3::4, env.layout.whisk_column] = matrix[::4, env.layout.whisk_column] = [0.0, 0.0, 2.0]  # grasped
        env.tip_sensor.force_matrix.assign(matrix.astype(np.float32))
        env.tip_sensor.total_force.assign(matrix.sum(axis=1).astype(np.float32))
        env._task_evaluate()
        paid.append(env._terms_t[:, 0, env.term_names.index("face_down")].numpy().copy())
    weight = env.task.rewards.face_down
    np.testing.assert_allclose(np.array(paid), [np.full(env.num_envs, weight * np.sqrt(2) * (1 + np.cos(t)) / 2)
                                                for t in tilts], rtol=1e-4)
    assert np.all(np.diff(np.array(paid)[:, 0]) > 0) and paid[0][0] > 0


# Each case's whisk origin (from its goal) and tilt, and where that puts the head's tip (0.24 m below
# the origin along the whisk's axis) from the bowl at its goal, against the rule's 0.09 m from the
# bowl's axis and 0.08 m above its bottom. The cases after the first three meet the release's whole
# rule (the whisk within its 0.1 m gate and 45 degrees of upright, every ball in).
STIRRING_CASES = {
    "at its goal": (False, (0.0, 0.0, 0.0), 0.0, True),  # tip on the axis, 3.95 cm up
    "a ball out": (True, (0.0, 0.0, 0.0), 0.0, False),
    "off its goal": (False, (0.12, 0.0, 0.0), 0.0, False),
    "near the rim": (False, (0.08, 0.0, 0.0), 0.0, True),  # tip 0.08 m out, 3.95 cm up
    "over the rim": (False, (0.095, 0.0, 0.0), 0.0, False),  # tip 0.095 m out: a blade on the rim
    "above the rim": (False, (0.0, 0.0, 0.06), 0.0, False),  # tip on the axis, 9.95 cm up
    # an earlier scripted solution's end: the head hanging beside the bowl, tip 0.171 m out, 2 mm up
    "beside the bowl": (False, (0.0, -0.07, -0.06), np.radians(-25.0), False),
}


@pytest.mark.parametrize("ball_out, whisk_offset, tilt, succeeds", STIRRING_CASES.values(), ids=STIRRING_CASES)
def test_success_needs_the_whisks_head_in_the_held_bowl_with_every_ball_in_it(env, ball_out, whisk_offset, tilt,
                                                                               succeeds):
    """The whisk head down within 0.1 m of its goal, its head's tip inside the rim (less the blades'
    half-width) and below it, over the bowl near its own goal, every ball inside, for hold_steps
    consecutive steps: then success ends the episode and its bonus is paid once."""
    place_for_stirring(env, ball_out, whisk_offset, tilt)
    paid = []
    for step in range(1, env.task.hold_steps + 1):
        env._task_evaluate()
        assert bool(env.success.numpy().all()) == (succeeds and step == env.task.hold_steps)
        assert bool(env.terminated.numpy().all()) == (succeeds and step == env.task.hold_steps)
        paid.append(env._terms_t[:, 0, env.term_names.index("success")].numpy().copy())
    np.testing.assert_array_equal(env.bowl_hold.numpy(), env.task.hold_steps)  # at its goal all along
    np.testing.assert_allclose(np.sum(paid, axis=0), env.task.rewards.success if succeeds else 0.0)


@pytest.mark.parametrize("physics", ["default", pytest.param("fast", marks=pytest.mark.slow)])
def test_the_balls_start_apart_in_the_bowl_and_stay_in_it(physics):
    """At the last stage (bowl and whisk moved, masses and friction drawn, pushes on): the balls
    start on the bowl's floor 120 degrees apart, ball i of a mirrored world where the mirror puts
    ball i of a plain one, and with the arms still the balls stay in the bowl for 30 steps; the
    contacts fit the capacities (no overflow, every step logged); on the task's physics and on the fast one."""
    env = BowlStirEnv(BowlStirConfig(env=EnvConfig(num_envs=4, seed=6, curriculum_stage=10, sim=PHYSICS[physics])))
    element = env._element_t.numpy()
    assert 0 < element.sum() < 4
    bowl = env.initial_p.numpy()[:, 1].astype(np.float64)
    balls = env.balls.initial_p.numpy().astype(np.float64)
    ring = np.array([[STIR_BALL_RING * np.cos(a), STIR_BALL_RING * np.sin(a), BALL_REST]
                     for a in np.radians([0.0, 120.0, 240.0])])
    for w in range(4):
        np.testing.assert_allclose(balls[w], bowl[w] + ring @ (H if element[w] else np.eye(3)), atol=1e-6)
        # Half a millimetre over the floor (1.8 cm thick), as authored: not half a millimetre into it.
        np.testing.assert_allclose(balls[w][:, 2] - STIR_BALL_RADIUS - bowl[w][2], 0.0185, atol=1e-6)
        gaps = np.linalg.norm(balls[w][:, None] - balls[w][None], axis=-1)[np.triu_indices(3, 1)]
        assert gaps.min() > 2 * STIR_BALL_RADIUS  # the release's overlapped
    contacts = []
    for _ in range(30):
        _, _, dones, extras = env.step(torch.zeros(4, env.num_actions))
        log = extras["log"]
        assert log["sim/overflow/contacts"].item() == 0 and log["sim/overflow/constraints"].item() == 0
        contacts.append(int(env.sim.solver.mjw_data.nacon.numpy()[0]) / 4)
        assert not dones.any()
    poses = env.sim.body_poses().astype(np.float64)
    for w in range(4):
        bowl_p, bowl_r = poses[w, env.layout.bowl_body, :3], quat_to_matrix(poses[w, env.layout.bowl_body, 3:])
        assert all(in_bowl(poses[w, b, :3], bowl_p, bowl_r) for b in env.layout.ball_body.numpy())
    # At rest: balls on the floor, the floor's corners, the whisk on two blades and its knob; the
    # box-box primitive of the fast physics puts 9-11 contacts, not 5, under the lying whisk.
    assert max(contacts) <= {"default": 12, "fast": 18}[physics]


@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.03, -0.02), (0.06, -0.02)])
def test_the_whisk_among_the_balls_fits_the_solver_capacities(env, offset):
    """The busiest contact state without hands: the whisk's four blades in the bowl among the three
    balls (up to 36 contacts and 92 constraint rows per world measured, against 100 and 400)."""
    place_for_stirring(env)
    q = env.sim.state_0.joint_q.numpy()
    whisk = env.objects.objects[0]
    for w in range(env.num_envs):
        c = w * env.sim.coords_per_world + whisk.coord
        q[c:c + 3] = np.asarray(env.task.whisk_goal) + [offset[0], 0.0, offset[1]]
    env.sim.state_0.joint_q.assign(q)
    solver = env.task.env.sim.solver
    for _ in range(3):
        _, _, _, extras = env.step(torch.zeros(env.num_envs, env.num_actions))
        data = env.sim.solver.mjw_data
        assert extras["log"]["sim/overflow/contacts"].item() == 0 and extras["log"]["sim/overflow/constraints"] == 0
        assert int(data.nacon.numpy()[0]) / env.num_envs < 0.5 * solver.nconmax
        assert data.nefc.numpy().max() < 0.5 * solver.njmax


def stir_the_bowl(seed, stage, mirrored, physics="default"):
    """Run the scripted solution in one world, plain or mirrored, on ``physics`` (a PHYSICS key).
    Returns the step it succeeded at (None if it did not), the largest contact count and constraint
    rows seen, the stir term paid over the episode and the last phases."""
    env = BowlStirEnv(BowlStirConfig(env=EnvConfig(num_envs=1, seed=seed, mirror_probability=float(mirrored),
                                                   curriculum_stage=stage, sim=PHYSICS[physics])))
    env.reset()
    assert env._element_t.tolist() == [int(mirrored)]
    planner = Simulation(SimConfig(scene=env.scene, num_worlds=1))
    stir = env.term_names.index("stir")

    def on_step(env):
        data = env.sim.solver.mjw_data
        return (int(data.nacon.numpy()[0]), int(data.nefc.numpy().max()), int(env.sim.step_overflow.numpy()[0]),
                float(env._terms_t[0, 0, stir]))

    succeeded, trace = follow_plans(scripted_solution(env, 0, planner), on_step)
    seen = np.array([t[1] for t in trace])
    assert not np.any(seen[:, 2].astype(int) & CAPACITY_OVERFLOWS), "contacts or constraint rows overflowed"
    return succeeded, seen[:, :2].max(axis=0), seen[:, 3].sum(), trace[-1][0]


def test_the_bowl_arms_palm_terms_measure_from_the_stance_that_pushes_the_bowl_to_its_goal():
    """The bowl arm's palm terms pay nothing with the palm where the scripted push stands, upright
    behind the bowl at its start (its curled middle fingertip on the outer wall, to push it along the
    line to its goal), in a plain and a mirrored world, and charge the ready pose over the rim for
    its 0.25 m and 1.72 rad from there. (They measured from a frame on the bowl's side, fingers down
    at the wall's mid height: 0.19 m and 0.79 rad from this stance, 0.23 m and 2.09 rad from the
    ready pose.)"""
    env = BowlStirEnv(BowlStirConfig(env=EnvConfig(num_envs=2, seed=1)))
    mirror = env.symmetry.joints(1)
    start = env.start_pose.numpy().astype(np.float64)
    bowl = np.array([0.10, 0.20, BOWL_REST])  # the nominal start, the left arm's side
    goal = np.asarray(env.task.bowl_goal)
    # The right arm pushes the bowl of a mirrored world: its stance behind the mirrored bowl, by IK.
    d = np.append((H @ goal - H @ bowl)[:2], 0.0)
    d /= np.linalg.norm(d)
    palm, rotation = pushing_palm(H @ bowl, d)
    stance = solve_palm_ik(env.sim, palm, rotation, mirror.apply(start))
    poses = np.zeros((2, 5, 7))
    poses[:, :, 6] = 1.0
    for w, view in enumerate((np.eye(3), H)):
        poses[w, 0, :3] = view @ [0.10, -0.325, 0.3]  # the whisk out of the way
        poses[w, 1, :3] = view @ bowl
        for b in range(3):
            a = 2 * np.pi * b / 3
            ring = [STIR_BALL_RING * np.cos(a), STIR_BALL_RING * np.sin(a), BALL_REST]
            poses[w, 2 + b, :3] = view @ (bowl + ring)
    distance, turn = (env.term_names.index(t) for t in ("palm_to_bowl", "palm_to_bowl_rotation"))
    terms = []
    for q in (np.stack([mirror.apply(stance), stance]), np.stack([start, mirror.apply(start)])):
        set_state(env, q, poses, np.zeros((2, 5, 3)), np.array([0, 1]), np.zeros((2, env.num_actions)))
        env.initial_p.assign(poses[:, :2, :3].astype(np.float32))
        env._task_evaluate()
        terms.append(env._terms_t.numpy()[:, 1, [distance, turn]].astype(np.float64))
    np.testing.assert_allclose(terms[0], 0.0, atol=3e-3)
    np.testing.assert_allclose(terms[1], [[-2 * 0.251, -0.5 * 1.718]] * 2, atol=2e-3)


@pytest.mark.parametrize("physics", ["default", pytest.param("fast", marks=pytest.mark.slow)])
@pytest.mark.parametrize("stage, seed, mirrored", [
    (0, 0, False), pytest.param(0, 0, True, marks=pytest.mark.slow),
    pytest.param(10, 4, False, marks=pytest.mark.slow), pytest.param(10, 4, True, marks=pytest.mark.slow)])
def test_a_scripted_wrap_and_push_stirs_the_balls_and_succeeds_within_an_episode(stage, seed, mirrored, physics):
    """The task's success is reached through the policy's own action interface, by stirring: from
    the ready pose one hand wraps its fingers round the lying whisk's handle, turns it head down while
    it carries it over the bowl's goal, lowers its head among the balls and circles it there, while
    the other hand pushes the bowl to its goal with its fingertips; the stir term pays, and the success
    condition (the whisk's head in the bowl) holds for the steps it needs inside the 100-step episode,
    within the solver's capacities, on the plain start and on its mirror image (the arms' roles
    swapped): at stage 0 (step 89 both) and at the last stage (seed 4, whisk and bowl moved and
    turned, masses, friction and pushes drawn: step 87 both). Of the last stage's seeds 0-7, 6
    succeed from the plain start and 5 from the mirrored one, three of each after step 95; seeds 5
    and 6 put the whisk where the palm cannot come down over its handle with its fingers that way
    round. Also on the fast physics the GPU configs train on; not at 1/60 s substeps, where the whisk
    slides along its axis through the wrapping fingers and the hand lets it go as it turns it upright."""
    succeeded, busiest, stirred, last = stir_the_bowl(seed, stage, mirrored, physics)
    assert succeeded is not None, last
    assert stirred > 0.0
    assert busiest[0] < 100 and busiest[1] < 400
