"""Box-lift kernels against independent NumPy references, their symmetry, and scripted cases."""

import ctypes

import newton
import numpy as np
import pytest
import torch

from symdex.sim.scene_description import CLEARANCE
from symdex.sim.simulation import SimConfig, Simulation, SolverConfig
from symdex.sim.symmetry import rotation_matrices as quat_to_matrix
from symdex.tasks import make_env, scripting
from symdex.tasks.base import EnvConfig
from symdex.tasks.box_lift import PALM_FACE_REAR_HALF, PALM_SURFACE_POINT, RIGHT_APPROACH, BoxLiftConfig, BoxLiftEnv
from symdex.tasks.box_lift.script import READY_ABOVE, READY_OUTWARDS, TILT, grasp_point, scripted_solution
from symdex.tasks.scripting import follow_plans
from holding import assert_finishing_outweighs_holding
from physics import one_world, trained_sim
from world_state import angle, write_worlds, yaw_quat

H = np.diag([1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def env() -> BoxLiftEnv:
    return BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=4, seed=3)))


def set_state(env, q, box_p, box_yaw, last_actions=None, mirrored=None):
    """Write robot joints, box pose, subtask assignment and last actions for every world, then FK."""
    sim = env.sim
    joint_q = sim.state_0.joint_q.numpy()
    for w in range(env.num_envs):
        c = w * sim.coords_per_world + env.box_coord
        joint_q[c:c + 7] = [*box_p[w], *yaw_quat(box_yaw[w])]
    write_worlds(env, q, joint_q, None if mirrored is None else np.asarray(mirrored).astype(int), last_actions)
    env.link_force.zero_()


def random_state(env, seed):
    rng = np.random.default_rng(seed)
    lower, upper = env.sim.joint_limits()
    lower, upper = np.maximum(lower, -np.pi), np.minimum(upper, np.pi)
    q = rng.uniform(lower, upper, (env.num_envs, env.num_actions))
    box_p = np.column_stack([rng.uniform(-0.1, 0.3, env.num_envs), rng.uniform(-0.2, 0.2, env.num_envs),
                             rng.uniform(0.08, 0.4, env.num_envs)])
    return q, box_p, rng.uniform(-1.0, 1.0, env.num_envs), rng.uniform(-1, 1, (env.num_envs, env.num_actions)), \
        rng.random(env.num_envs) < 0.5


def reference_observation(env, w, k):
    sim, layout = env.sim, env.layout
    body_q = sim.state_0.body_q.numpy().astype(np.float64)
    base = w * sim.bodies_per_world
    agent = int(env.subtask_agent[w, k])
    palm = body_q[base + sim.robots[agent].palm_body]
    box = body_q[base + env.layout.box_body]
    box_r = quat_to_matrix(box[3:])
    approach = RIGHT_APPROACH if agent == 0 else H @ RIGHT_APPROACH @ H
    dofs = np.arange(agent * 22, agent * 22 + 22)
    q = sim.state_0.joint_q.numpy()[sim._robot_coords[w, dofs]]
    qd = sim.state_0.joint_qd.numpy()[sim._robot_dofs[w, dofs]]
    lower, upper = sim.joint_limits()
    qn = 2 * (q - lower[dofs]) / (upper[dofs] - lower[dofs]) - 1
    obs = np.concatenate([palm[:3], quat_to_matrix(palm[3:]).ravel(), qn, qd, box[:3], box_r.ravel(),
                          grasp_point(env, box[:3], box_r, agent), (box_r @ approach).ravel(),
                          [layout.half_length], env.last_actions.numpy()[w, dofs]])
    twist = sim.state_0.body_qd.numpy()[base + env.layout.box_body]
    other = body_q[base + sim.robots[1 - agent].palm_body]
    params = env.object_params.numpy()[w]
    critic = np.concatenate([obs, twist[:3], twist[3:], other[:3], quat_to_matrix(other[3:]).ravel(), params])
    return np.clip(obs, -50, 50), np.clip(critic, -50, 50)


def palm_terms(env, w, agent):
    sim, layout = env.sim, env.layout
    body_q = sim.state_0.body_q.numpy().astype(np.float64)
    base = w * sim.bodies_per_world
    palm = body_q[base + sim.robots[agent].palm_body]
    box = body_q[base + layout.box_body]
    box_r, palm_r = quat_to_matrix(box[3:]), quat_to_matrix(palm[3:])
    side = grasp_point(env, box[:3], box_r, agent)
    approach = RIGHT_APPROACH if agent == 0 else H @ RIGHT_APPROACH @ H
    return np.linalg.norm(palm[:3] + palm_r @ PALM_SURFACE_POINT - side), angle(palm_r, box_r @ approach)


def reference_rewards(env, w, k):
    sim, cfg = env.sim, env.task
    agent = int(env.subtask_agent[w, k])
    body_q = sim.state_0.body_q.numpy().astype(np.float64)
    box = body_q[w * sim.bodies_per_world + env.layout.box_body]
    distance, rot = palm_terms(env, w, agent)
    aligned = all(d < cfg.align_distance and a < cfg.align_angle for d, a in (palm_terms(env, w, a) for a in (0, 1)))
    goal = np.asarray(cfg.goal)
    progress = max(np.linalg.norm(goal - env.initial_box_p.numpy()[w]) - np.linalg.norm(goal - box[:3]), 0) if aligned else 0
    force = env.link_force.numpy().reshape(env.num_envs, 2, 5, 3)[w, agent]
    touching = float((np.linalg.norm(force, axis=-1) > cfg.contact_threshold).any())
    dofs = np.arange(agent * 22 + 6, agent * 22 + 22)
    qi, vi = sim._robot_coords[w, dofs], sim._robot_dofs[w, dofs]
    q, qd = sim.state_0.joint_q.numpy()[qi], sim.state_0.joint_qd.numpy()[vi]
    target = sim.control.joint_target_q.numpy()[qi]
    torque = sim.model.joint_target_ke.numpy()[vi] * (target - q) - sim.model.joint_target_kd.numpy()[vi] * qd
    orientation = 2.5 - angle(quat_to_matrix(box[3:]), np.eye(3)) if aligned else 0.0
    values = np.array([-distance, -rot, progress, orientation, touching, np.abs(torque * qd).sum(),
                       float(env.success.numpy()[w])])
    return env._task_weights(env.curriculum_stage)[k] * values


def test_observations_match_the_numpy_reference(env):
    for seed in range(3):
        set_state(env, *random_state(env, seed))
        env._task_observations(env.obs, env.critic)
        obs, critic = env.get_observations(), env.get_observations()
        for k, name in enumerate(env.subtask_names):
            for w in range(env.num_envs):
                ref_obs, ref_critic = reference_observation(env, w, k)
                np.testing.assert_allclose(obs[name]["policy"][w].numpy(), ref_obs, atol=2e-5)
                np.testing.assert_allclose(critic[name]["critic"][w].numpy(), ref_critic, atol=2e-5)


def test_rewards_match_the_numpy_reference(env):
    rng = np.random.default_rng(11)
    for seed in range(3):
        q, box_p, yaw, actions, mirrored = random_state(env, 20 + seed)
        set_state(env, q, box_p, yaw, actions, mirrored)
        env.initial_box_p.assign(np.column_stack([rng.uniform(0, 0.2, 4), rng.uniform(-.1, .1, 4),
                                                  np.full(4, .0755)]))
        env.episode_length.zero_()
        env.success_steps.zero_()
        env.sim.step(torch.as_tensor(actions, dtype=torch.float32))  # physics, contacts and PD torques
        env._task_evaluate()
        terms = env._terms_t.numpy()
        for w in range(env.num_envs):
            for k in range(env.num_subtasks):
                np.testing.assert_allclose(terms[w, k], reference_rewards(env, w, k), rtol=1e-4, atol=1e-4)
                assert env._rewards_t[w, k].item() == pytest.approx(terms[w, k].sum(), rel=1e-5, abs=1e-4)


def test_targets_are_the_reward_kernels_grasp_points_and_goal(env):
    # Random arms, boxes (yawed) and assignments: the distance the kernel rewards each subtask's palm
    # for is its grasping face's distance to that subtask's target point.
    for seed in range(3):
        q, box_p, yaw, actions, mirrored = random_state(env, 40 + seed)
        set_state(env, q, box_p, yaw, actions, mirrored)
        env._task_evaluate()
        targets = env.targets()
        body_q = env.sim.body_poses().astype(np.float64)
        for w in range(env.num_envs):
            for k in range(env.num_subtasks):
                palm = body_q[w, env.sim.robots[int(env.subtask_agent[w, k])].palm_body]
                face = palm[:3] + quat_to_matrix(palm[3:]) @ PALM_SURFACE_POINT
                assert np.linalg.norm(face - targets.points[w, k]) == pytest.approx(
                    env.palm_distances.numpy()[w, k], rel=1e-4, abs=1e-5)
        assert targets.names[2] == "box goal"
        np.testing.assert_allclose(targets.points[:, 2], np.tile(np.array(env.layout.goal), (env.num_envs, 1)))


def mirror_box(box_p, yaw):
    return box_p * [1, -1, 1], -yaw


def test_the_box_start_draws_x_and_y_apart_within_the_y_range():
    """At the last stage, where the box pose spans its full reset ranges (the contract checks the
    starts' symmetry)."""
    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=64, seed=1, curriculum_stage=10)))
    box_q = lambda: env.sim.state_0.joint_q.numpy().reshape(64, -1)[:, env.box_coord:env.box_coord + 7]
    xs, ys = [], []
    for _ in range(6):
        env.reset()
        pose = box_q()
        xs.append(pose[:, 0])
        ys.append(pose[:, 1])
    xs, ys = np.concatenate(xs), np.concatenate(ys)
    # x and y are drawn independently: a shared draw once made |y| = |x - 0.1| in every world
    # (squares, so that mirroring does not hide it; that correlation was 1.0).
    assert abs(np.corrcoef((xs - 0.1) ** 2, ys ** 2)[0, 1]) < 0.5
    assert ys.min() >= -0.1 - 1e-6 and ys.max() <= 0.1 + 1e-6


def solve_palm_ik(env, target_p, target_r, start=None):
    """The palm's surface point at ``target_p`` turned ``target_r``, from ``start`` (else the default
    pose), by the scripts' IK on the env's own simulation (which it moves)."""
    sim = env.sim
    return scripting.solve_palm_ik(sim, target_p, target_r, sim.default_q if start is None else start,
                                   point=PALM_SURFACE_POINT)


def _in_palm_frame(env, q, agent, bodies):
    """Positions of world 0's ``bodies`` in the frame of ``agent``'s palm, with the robots at joints ``q``."""
    set_state(env, q, np.tile([0.1, 0.0, 0.3], (env.num_envs, 1)), np.zeros(env.num_envs))
    body_q = env.sim.state_0.body_q.numpy().astype(np.float64)
    palm = body_q[env.sim.robots[agent].palm_body]
    return [quat_to_matrix(palm[3:]).T @ (body_q[b, :3] - palm[:3]) for b in bodies]


@pytest.mark.parametrize("agent", [0, 1])
def test_target_palm_frame_is_a_grasp(env, agent):
    """The target frame on each arm's side of the box: flexing the fingers moves them into the box,
    the thumb is on the upper side (not pressed into the table), and the palm point is the centre of
    the palm's grasping face."""
    sim, robot = env.sim, env.sim.robots[agent]
    approach = env.layout.approach.numpy()[agent].astype(np.float64)  # what the reward kernel reads
    inwards = -env.layout.side_sign.numpy()[agent]  # box frame y from this arm's side to the centre
    lower, upper = sim.joint_limits()
    open_hand = np.tile(np.clip(sim.default_q, lower, upper), (env.num_envs, 1))
    flexed = open_hand.copy()
    for joint in ("jif2", "jif3", "jif4"):
        d = robot.dof_offset + robot.joint_names.index(joint)
        flexed[:, d] = np.clip(open_hand[:, d] + 1.0, lower[d], upper[d])
    index_tip, thumb_tip = robot.fingertip_bodies[0], robot.fingertip_bodies[3]
    tip_open, thumb = _in_palm_frame(env, open_hand, agent, (index_tip, thumb_tip))
    (tip_flexed,) = _in_palm_frame(env, flexed, agent, (index_tip,))
    into_box = inwards * (approach @ (tip_flexed - tip_open))[1]
    assert into_box > 0.05, into_box
    assert (approach @ thumb)[2] > 0.05, approach @ thumb

    model = sim.model
    shapes = [s for s in np.flatnonzero(model.shape_body.numpy() == robot.palm_body)
              if model.shape_type.numpy()[s] == int(newton.GeoType.BOX)]
    assert len(shapes) == 1
    transform = model.shape_transform.numpy()[shapes[0]].astype(np.float64)
    half_x = model.shape_scale.numpy()[shapes[0]][0]
    face = transform[:3] + quat_to_matrix(transform[3:]) @ [half_x, 0.0, 0.0]
    assert (face - transform[:3])[0] > 0  # the face the fingers flex towards
    np.testing.assert_allclose(np.array(env.layout.palm_point), face, atol=1e-4)
    np.testing.assert_allclose(PALM_SURFACE_POINT, face, atol=1e-4)
    np.testing.assert_allclose(PALM_FACE_REAR_HALF, model.shape_scale.numpy()[shapes[0]][2], atol=1e-4)


def _box_clearance(env, body_q, shape):
    """Distance from a capsule shape of world 0 to the box (negative: inside), sampled along its axis."""
    model = env.sim.model
    radius, half_height = model.shape_scale.numpy()[shape][:2]
    local = model.shape_transform.numpy()[shape].astype(np.float64)
    body = body_q[model.shape_body.numpy()[shape]]
    body_r = quat_to_matrix(body[3:])
    axis = body_r @ quat_to_matrix(local[3:])[:, 2]
    centre = body[:3] + body_r @ local[:3]
    box = body_q[env.layout.box_body]
    half = np.asarray(env.box_half_extents)
    points = (centre + np.outer(np.linspace(-half_height, half_height, 41), axis) - box[:3]) @ quat_to_matrix(box[3:])
    excess = np.abs(points) - half
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=1) + np.minimum(excess.max(axis=1), 0.0)
    return float(outside.min() - radius)


def test_palm_at_the_target_keeps_the_arm_out_of_the_box(env):
    """With the palm's face on the target, the wrist and the rest of the arm stay clear of the box
    (a palm centred on the side pushed the flange 2.9 cm into it)."""
    half_z = env.box_half_extents[2]
    box_p = np.array([0.1, 0.0, half_z])
    target = grasp_point(env, box_p, np.eye(3), 0)
    q = None
    for height in (0.1, 0.05, 0.0):  # from above: straight from the default pose, the wrist runs into its limit
        q = solve_palm_ik(env, target + [0.0, 0.0, height], RIGHT_APPROACH, start=q)
    n = env.num_envs
    set_state(env, np.tile(q, (n, 1)), np.tile(box_p, (n, 1)), np.zeros(n))
    d, a = palm_terms(env, 0, 0)
    assert d < 1e-4 and a < 1e-3
    shape_body, shape_type = env.sim.model.shape_body.numpy(), env.sim.model.shape_type.numpy()
    body_q = env.sim.state_0.body_q.numpy().astype(np.float64)
    arm = env.sim.robots[0].link_bodies[1:7]
    capsules = [s for s in range(len(shape_body) // n)
                if shape_body[s] in arm and shape_type[s] == int(newton.GeoType.CAPSULE)]
    assert len(capsules) == 6
    clearance = {s: _box_clearance(env, body_q, s) for s in capsules}
    assert min(clearance.values()) > 0.005, clearance


def test_episodes_start_in_a_pre_grasp_that_touches_nothing():
    """Each palm starts in its target orientation, out from and above its grasp point on the nominal
    box; with the box at any corner of the reset range (x, y, yaw), holding that pose touches nothing."""
    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=8, seed=11)))
    n = env.num_envs
    ready = np.tile(env.start_pose.numpy().astype(np.float64), (n, 1))
    half_z = env.box_half_extents[2]
    nominal = np.array([0.1, 0.0, half_z])
    set_state(env, ready, np.tile(nominal, (n, 1)), np.zeros(n))
    body_q = env.sim.state_0.body_q.numpy().astype(np.float64)
    for agent, outwards in ((0, -1.0), (1, 1.0)):
        palm = body_q[env.sim.robots[agent].palm_body]
        palm_r = quat_to_matrix(palm[3:])
        offset = palm[:3] + palm_r @ PALM_SURFACE_POINT - grasp_point(env, nominal, np.eye(3), agent)
        np.testing.assert_allclose(offset, [0.0, READY_OUTWARDS * outwards, READY_ABOVE], atol=2e-3)
        assert angle(palm_r, env.layout.approach.numpy()[agent]) < 0.01

    rnd = env.task.randomization
    corners = np.array([(x, y, yaw) for x in rnd.box_x for y in rnd.box_y for yaw in rnd.box_yaw])
    box_p = np.column_stack([corners[:, :2], np.full(n, half_z + CLEARANCE)])
    set_state(env, ready, box_p, corners[:, 2], np.zeros((n, 44)), np.zeros(n, bool))
    for _ in range(10):
        env.step(torch.zeros(n, env.num_actions))
        assert not env.link_force.numpy().any()
        moved = np.linalg.norm(env.sim.body_poses()[:, env.layout.box_body, :3] - box_p, axis=1)
        assert moved.max() < 2e-3, moved


@pytest.mark.parametrize("physics", ["default", pytest.param("fast", marks=pytest.mark.slow)])
@pytest.mark.parametrize("seed, stage, tilt, mirrored", [
    (0, 0, TILT, False), pytest.param(0, 0, TILT, True, marks=pytest.mark.slow),
    pytest.param(1, 10, 0.0, False, marks=pytest.mark.slow), (4, 10, 0.0, False)])
def test_a_scripted_squeeze_lifts_the_box_to_the_goal_within_an_episode(seed, stage, tilt, mirrored, physics):
    """The task is solvable in the simulation through the policy's own action interface: joint
    waypoints from inverse kinematics, tracked at the action's rate limit, hold the box at the goal
    for the 20 steps success needs, well inside the 100-step episode, and no arm link touches
    anything (the last curriculum stage penalises that with -1000 a step). Stage 10 draws the box
    pose, mass, friction and pushes from their full ranges; at stage 0 the palms turn (TILT) to keep
    the upper arms apart above the nominal box. Mirrored: the world of the mirror element, each arm
    on the other's side. The carry turns the box to the goal's yaw: seed 4's box starts 0.54 rad
    (31 degrees) off it, more than the goal's 0.5 rad orientation tolerance. On the task's physics
    and on the fast one configs/box_lift.toml trains on, 1/80 s substeps (success at steps 54 / 58
    at stage 0, plain and mirrored alike, 55 / 55 at stage 10 seed 1, 66 / 66 at seed 4), and
    finishing pays more than holding the box there unfinished would (tests/holding.py)."""
    sim = SimConfig() if physics == "default" else one_world(trained_sim("box_lift"))
    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=1, seed=seed, mirror_probability=float(mirrored),
                                                 curriculum_stage=stage, sim=sim)))
    env.reset()
    planner = Simulation(SimConfig(scene=env.scene, num_worlds=1))
    succeeded, trace = follow_plans(scripted_solution(env, 0, planner, tilt),
                                    on_step=lambda e: (bool(e.link_force.numpy().any()), e.terms.numpy()[0].copy()))
    touched = [step for step, (_, (touching, _)) in enumerate(trace, start=1) if touching]
    assert not touched, f"an arm link touched something at steps {touched}"
    assert succeeded is not None and succeeded <= 80, (len(trace), env.sim.body_poses()[0, env.layout.box_body])
    assert_finishing_outweighs_holding(env, [paid for _, (_, paid) in trace])


def palms_on_the_box_at(env, box_p):
    """Both arms' joints with each palm on its grasp point of an unrotated box at ``box_p``."""
    q = solve_palm_ik(env, grasp_point(env, box_p, np.eye(3), 0), RIGHT_APPROACH)
    return np.concatenate([q[:22], env.symmetry.joints(1).apply(q)[22:]])  # the left arm mirrors the right


def test_scripted_box_at_target_with_aligned_palms(env):
    """Box held at the goal, both palms on its sides: hand-computed reward, success on the 20th step."""
    cfg = env.task
    goal = np.asarray(cfg.goal)
    q = palms_on_the_box_at(env, goal)
    n = env.num_envs
    set_state(env, np.tile(q, (n, 1)), np.tile(goal, (n, 1)), np.zeros(n), np.zeros((n, 44)), np.zeros(n, bool))
    start = np.array([0.1, 0.0, 0.0755])
    env.initial_box_p.assign(np.tile(start, (n, 1)).astype(np.float32))
    env.episode_length.zero_()
    env.success_steps.zero_()
    for agent in (0, 1):
        d, a = palm_terms(env, 0, agent)
        assert d < 1e-4 and a < 1e-3
    w = cfg.rewards
    expected = w.progress * np.linalg.norm(goal - start) + w.box_rotation * 2.5  # alignment terms ~0
    for step in range(1, cfg.hold_steps + 1):
        env._task_evaluate()
        succeeded = bool(env.success.numpy()[0])
        assert succeeded == (step == cfg.hold_steps)
        assert bool(env.terminated.numpy()[0]) == succeeded and not env.time_out.numpy()[0]
        bonus = w.success if succeeded else 0.0
        np.testing.assert_allclose(env._rewards_t.numpy()[0], expected + bonus, atol=1e-3)
    assert env.success_steps.numpy()[0] == cfg.hold_steps


def test_the_box_rotation_gate_needs_both_palms_aligned(env):
    goal = np.asarray(env.task.goal)
    q = np.tile(palms_on_the_box_at(env, goal), (env.num_envs, 1))
    q[1, 22] += 0.3  # world 1: the left palm swings off its side
    q[2, 0] += 0.3  # world 2, mirrored: the right palm does
    n = env.num_envs
    set_state(env, q, np.tile(goal, (n, 1)), np.zeros(n), np.zeros((n, 44)), np.array([False, False, True, True]))
    aligned = [[palm_terms(env, w, a)[0] < env.task.align_distance for a in (0, 1)] for w in range(n)]
    assert aligned == [[True, True], [True, False], [False, True], [True, True]]
    env._task_evaluate()
    paid = env.task.rewards.box_rotation * 2.5  # the box sits upright at the goal
    np.testing.assert_allclose(env._terms_t[:, :, 3].numpy(), [[paid] * 2, [0.0] * 2, [0.0] * 2, [paid] * 2],
                               atol=1e-3)


def test_arm_link_on_the_table_is_penalised(env):
    q = np.tile(np.clip(env.sim.default_q, *env.sim.joint_limits()), (env.num_envs, 1))
    q[0, 1:3] = (-1.65, -1.6)  # world 0: the right arm folds back and its forearm (link 4) hits the table
    set_state(env, q, np.tile([0.1, 0.0, 0.0755], (env.num_envs, 1)), np.zeros(env.num_envs),
              np.zeros((env.num_envs, 44)), np.zeros(env.num_envs, bool))
    env.sim.step(torch.zeros(env.num_envs, 44))
    env._task_evaluate()
    contact = env._terms_t[:, :, 4].numpy()
    weight = env._task_weights(env.curriculum_stage)[0, 4]
    assert contact[0, 0] == pytest.approx(weight)  # side_a is held by the right arm in world 0
    assert contact[0, 1] == 0.0 and np.all(contact[1:] == 0.0)


def test_timeouts_are_flagged_apart_from_failures():
    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=2, episode_length=5)))
    for step in range(1, 6):
        _, rewards, dones, extras = env.step(torch.zeros(2, 44))
        assert torch.isfinite(rewards).all()
        assert bool(dones.all()) == (step == 5) and bool(extras["time_outs"].all()) == (step == 5)
    assert not extras["success"].any()
    assert set(extras["final_observations"].keys()) == set(env.subtask_names)
    assert (env.episode_length_buf == 0).all()


def test_randomization_stage_zero_is_the_midpoint_and_stage_ten_spans_the_range():
    cfg = BoxLiftConfig(env=EnvConfig(num_envs=32, seed=4))
    env = BoxLiftEnv(cfg)
    rnd = cfg.randomization
    params = env.object_params.numpy()
    np.testing.assert_allclose(params[:, 0], np.mean(rnd.mass), rtol=1e-6)
    np.testing.assert_allclose(params[:, 1], np.mean(rnd.friction), rtol=1e-6)
    mu = env.sim.model.shape_material_mu.numpy()[env.objects.friction_shapes.numpy()]
    np.testing.assert_allclose(mu, np.mean(rnd.friction), rtol=1e-6)
    samples = []
    for _ in range(4):  # mass is drawn per world at each stage change, friction per episode
        env.set_curriculum_stage(10)
        env.reset()
        samples.append(env.object_params.numpy().copy())
    samples = np.concatenate(samples)
    for col, (lo, hi) in enumerate((rnd.mass, rnd.friction)):
        assert samples[:, col].min() >= lo - 1e-6 and samples[:, col].max() <= hi + 1e-6
        assert samples[:, col].min() < lo + 0.1 * (hi - lo) and samples[:, col].max() > hi - 0.1 * (hi - lo)
    np.testing.assert_allclose(env.sim.model.body_mass.numpy()[env.box_body.numpy()], samples[-32:, 0], rtol=1e-6)
    box_p = env.sim.body_poses()[:, env.layout.box_body, :3]  # stage 10's reset: the box's full ranges
    for axis, (lo, hi) in enumerate((rnd.box_x, rnd.box_y)):
        assert box_p[:, axis].min() >= lo - 1e-4 and box_p[:, axis].max() <= hi + 1e-4
        assert box_p[:, axis].max() - box_p[:, axis].min() > 0.5 * (hi - lo)


def test_the_box_starts_at_its_nominal_pose_at_stage_zero_and_spreads_with_the_curriculum():
    """The start-state curriculum: every stage-0 episode starts with the box at the reset ranges'
    midpoint (x 0.1, y 0, yaw 0), and its spread widens stage by stage."""
    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=32, seed=5)))
    rnd = env.task.randomization
    spreads = []
    for stage in (0, 3, 10):
        env.set_curriculum_stage(stage)
        env.reset()
        box = env.sim.body_poses()[:, env.layout.box_body].astype(np.float64)
        yaw = 2 * np.arctan2(box[:, 5], box[:, 6])
        if stage == 0:
            np.testing.assert_allclose(box[:, :2], np.tile([np.mean(rnd.box_x), 0.0], (32, 1)), atol=1e-5)
            np.testing.assert_allclose(yaw, 0.0, atol=1e-5)
        spreads.append(box[:, 1].std())
    assert spreads[0] < 1e-5 < spreads[1] < spreads[2]


def test_the_collision_penalty_starts_small_and_ramps_to_the_papers_value():
    """-1 a step at stage 0 (the release's -10 outweighs the reach term under an untrained policy),
    growing geometrically to the paper's -1000 at the last stage; energy likewise to -1e-3."""
    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=2)))
    contact = [env._task_weights(stage)[0, 4] for stage in range(11)]
    energy = [env._task_weights(stage)[0, 5] for stage in range(11)]
    assert contact[0] == pytest.approx(-1.0) and contact[10] == pytest.approx(-1000.0)
    assert contact[5] == pytest.approx(-np.sqrt(1000.0))
    assert all(later < earlier for earlier, later in zip(contact, contact[1:]))
    assert energy[0] == pytest.approx(-1e-6) and energy[10] == pytest.approx(-1e-3)


def test_an_untrained_policy_in_the_ready_pose_earns_only_its_distance_penalties():
    """Zero actions from the ready pose at stage 0: the palms are 16 cm from their grasp points,
    outside the gate, so progress and the box's orientation pay nothing (the ungated orientation
    term paid ~+8.6 a step per subtask for this), and the reward is the palm terms' small negative."""
    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=4, seed=2)))
    weights = env._task_weights(0)
    for _ in range(5):
        _, rewards, _, _ = env.step(torch.zeros(env.num_envs, env.num_actions))
        terms = env._terms_t.numpy()
        np.testing.assert_array_equal(terms[:, :, 2:4], 0.0)  # progress, box orientation: gated off
        distance = -terms[:, :, 0] / weights[0, 0]
        assert np.all((distance > 0.15) & (distance < 0.18)), distance
        assert torch.all(rewards < 0) and torch.all(rewards > -0.1)
    assert not env.both_aligned.numpy().any()


def test_success_needs_the_box_upright_at_the_goal_and_held_by_both_palms(env):
    """Position alone does not succeed: an upright box at the goal with a palm off its side, or a
    box standing on its end within 5 cm of the goal, never completes the 20-step hold."""
    goal = np.asarray(env.task.goal)
    n = env.num_envs
    held = palms_on_the_box_at(env, goal)
    palm_off = held.copy()
    palm_off[22] += 0.3  # the left palm swings off its side
    on_end = goal - [0.0, 0.0, goal[2] - env.box_half_extents[1]]  # resting on a y face: 3 cm below the goal
    upright, rolled = (0.0, 0.0, 0.0, 1.0), (np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4))
    for q, box_p, box_quat in ((palm_off, goal, upright), (held, on_end, rolled)):
        set_state(env, np.tile(q, (n, 1)), np.tile(box_p, (n, 1)), np.zeros(n), np.zeros((n, 44)), np.zeros(n, bool))
        joint_q = env.sim.state_0.joint_q.numpy()
        for w in range(n):
            c = w * env.sim.coords_per_world + env.box_coord
            joint_q[c + 3:c + 7] = box_quat
        env.sim.state_0.joint_q.assign(joint_q)
        newton.eval_fk(env.sim.model, env.sim.state_0.joint_q, env.sim.state_0.joint_qd, env.sim.state_0)
        assert np.linalg.norm(env.sim.body_poses()[:, env.layout.box_body, :3] - goal, axis=1).max() < \
            env.task.goal_tolerance
        env.episode_length.zero_()
        env.success_steps.zero_()
        for _ in range(env.task.hold_steps + 5):
            env._task_evaluate()
            assert not env.success.numpy().any()
        assert not env.success_steps.numpy().any()


def _overflow_log(extras):
    return {k.removeprefix("sim/overflow/"): v.item() for k, v in extras["log"].items() if k.startswith("sim/overflow/")}


def test_solver_overflows_are_logged_and_only_capacity_overflows_printed(env, capfd):
    """Dropped constraint rows make the physics wrong without an error: every step logs the share
    of worlds whose solver ran out of rows (printed too) or hit an iteration limit (not printed: a
    squeezing grasp does that now and then, and 4096 worlds flooded the log with it)."""
    env.reset()
    _, _, _, extras = env.step(torch.zeros(env.num_envs, 44))
    assert _overflow_log(extras) == dict.fromkeys(["constraints", "contacts", "iterations", "line_search", "other"], 0.0)

    def first_steps(solver, steps=2):
        starved = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=2, sim=SimConfig(solver=solver))))
        starved.reset()
        ctypes.CDLL(None).fflush(None)  # kernels print through C's stdio
        capfd.readouterr()
        logs = [_overflow_log(starved.step(torch.zeros(2, 44))[3]) for _ in range(steps)]
        ctypes.CDLL(None).fflush(None)
        return logs, capfd.readouterr().out

    logs, printed = first_steps(SolverConfig(njmax=8))  # a resting box needs 16 rows
    assert [log["constraints"] for log in logs] == [1.0, 1.0] and "nefc overflow" in printed
    # One line search of the first step's middle substeps runs out, in both worlds; none later.
    logs, printed = first_steps(SolverConfig(ls_iterations=1))
    assert [log["line_search"] for log in logs] == [1.0, 0.0] and "limit reached" not in printed


def test_bad_input_is_rejected(env):
    with pytest.raises(KeyError, match="unknown task 'box_lfit'"):
        make_env("box_lfit")
    with pytest.raises(ValueError, match="env.sim.device is set by env.device"):
        BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=1, sim=SimConfig(device="cuda"))))
    with pytest.raises(ValueError, match="outside the arm's joint limits"):  # joint 3 stops at 0.061 rad
        BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=1), ready_arm_q=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0)))


def test_observation_noise_is_independent_of_the_reset_draws():
    """Every random purpose has its own stream: at the last stage, the noise on the observed box
    position is uncorrelated with the box's sampled start (they once came from one stream)."""
    n = 64
    env = BoxLiftEnv(BoxLiftConfig(env=EnvConfig(num_envs=n, seed=2, episode_length=3, curriculum_stage=10)))
    offset = env.obs_layout.offsets(env.agent_action_dim)["box_position"]
    for step in range(1, 11):
        obs, *_ = env.step(torch.zeros(n, env.num_actions))
        if step % 3 == 1:  # an episode's second observation: the counters of its reset and its step agree
            start = env.initial_box_p.numpy()[:, 0]
            for name in env.subtask_names:
                drawn = obs[name]["policy"][:, offset].numpy()[:, 0] - env.sim.body_poses()[:, env.layout.box_body, 0]
                assert np.abs(drawn).max() <= env.task.randomization.object_position_noise + 1e-5
                assert abs(np.corrcoef(drawn, start)[0, 1]) < 0.5, (step, name)
