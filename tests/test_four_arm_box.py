"""The four-arm box task: its flaps and rules, and a scripted solution that succeeds from each of the
four rotations (C4), with the worlds staying rotated copies of one another through the contacts."""

import numpy as np
import pytest
import torch

from kinematics import CUBE_IN_PALM, HAND_CLOSED, HAND_OPEN, HAND_RELEASE, palm_down, quat_to_matrix, solve_palm_ik
from symdex.sim.simulation import SimConfig, Simulation, SolverConfig
from symdex.tasks.four_arm_box import FLAP_POINT, FourArmBoxConfig, FourArmBoxEnv, four_arm_env
from symdex.tasks.observations import PALM_SURFACE_POINT

CARRY_SETTLE = 8  # steps over the drop point before the hand opens
FALL_STEPS = 6  # steps from the first picker's opening until its cube is out of the second's way
FLAT_HAND = np.array(FourArmBoxConfig().flap_ready_q[6:])
# Flap angles the pushing palm passes through on the way shut (rad), then pressing on the shut flap.
FLAP_ARC = (1.9, 1.6, 1.25, 0.9, 0.55, 0.25, 0.0)


def make(**env):
    import dataclasses

    return FourArmBoxEnv(FourArmBoxConfig(env=dataclasses.replace(four_arm_env(), **env)))


def planning_sim():
    """One world of the scene for the IK (arm 0's kinematics; every arm's are its turned copy)."""
    return Simulation(SimConfig(scene="four_arm_box", num_worlds=1, solver=SolverConfig(cone="elliptic")))


def turn(g):
    """R_z(90 g degrees)."""
    c, s = np.round(np.cos(np.pi / 2 * g)), np.round(np.sin(np.pi / 2 * g))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def arm0(sim, joints):
    """All robots' joints for the planning sim: arm 0's ``joints``, the others at their default."""
    q = np.clip(sim.default_q, *sim.joint_limits()).astype(np.float64)
    q[:22] = joints
    return q


def pick_plan(sim, start, cube_p, cube_yaw, drop_p):
    """Arm 0's waypoints (its 22 joints) for a cube at ``cube_p``: over it, down round it, close, up,
    over ``drop_p``, wait there, open, back up and out to its start. The fingers point along the cube
    face normal nearest +y, which keeps the wrist in reach."""
    yaw = cube_yaw + np.round((np.pi / 2 - cube_yaw) / (np.pi / 2)) * np.pi / 2
    rot = palm_down(yaw)

    def palm_for(cube_at, q_from):
        return solve_palm_ik(sim, np.asarray(cube_at) - rot @ CUBE_IN_PALM, rot, q_from)

    q_over = palm_for(cube_p + [0.0, 0.0, 0.07], arm0(sim, start))
    q_grasp = palm_for(cube_p, q_over)
    q_up = palm_for([cube_p[0], cube_p[1], drop_p[2]], q_grasp)
    q_drop = palm_for(drop_p, q_up)
    stops = [(q_over, HAND_OPEN, "over"), (q_grasp, HAND_OPEN, "descend"), (q_grasp, HAND_CLOSED, "close"),
             (q_up, HAND_CLOSED, "lift"), (q_drop, HAND_CLOSED, "carry"), (q_drop, HAND_CLOSED, "wait"),
             (q_drop, HAND_RELEASE, "release"), (q_up, HAND_OPEN, "retreat"), (start, HAND_OPEN, "out")]
    return [(np.concatenate([arm[:6], hand]), phase) for arm, hand, phase in stops]


def flap_plan(sim, start, hinge, closed_u, normal):
    """Arm 0's waypoints for a flap at its -x side: its palm face on the flap's push point, facing it,
    fingers towards the hinge, pushed round the hinge until the flap is shut, then pressing on it.
    ``hinge``, ``closed_u`` (across the box) and ``normal`` (the shut flap's outer face) are the
    flap's, turned into arm 0's frame."""
    def pose(theta, off):
        u = np.cos(theta) * closed_u + np.sin(theta) * normal
        n = np.cos(theta) * normal - np.sin(theta) * closed_u
        x, z = -n, -u
        rot = np.column_stack([x, np.cross(z, x), z])
        return hinge + FLAP_POINT[1] * u + (FLAP_POINT[2] + off) * n, rot

    q = arm0(sim, start)
    stops = []
    for theta, off, phase in [(FLAP_ARC[0], 0.06, "ready"), (FLAP_ARC[0], 0.03, "touch"), (FLAP_ARC[0], 0.03, "hold")] + [
            (t, 0.0, "close") for t in FLAP_ARC[1:]] + [(0.0, -0.01, "press")]:
        p, rot = pose(theta, off)
        q = solve_palm_ik(sim, p, rot, q, point=PALM_SURFACE_POINT)
        stops.append((np.concatenate([q[:6], FLAT_HAND]), phase))
    return stops


def plan_world(env, sim, w, roles=("place", "flap")):
    """The waypoints of every arm of ``roles`` in world ``w`` (the others: None), from where its
    objects are: each arm plans as arm 0 would on the scene turned back by the element that takes
    arm 0 to it."""
    start = env.start_pose.numpy().astype(np.float64)
    poses = env.sim.body_poses()[w].astype(np.float64)
    agent = env.subtask_agent.numpy()[w]
    arm_element = env.arm_elements()
    plans = [None] * 4
    for k, name in enumerate(env.subtask_names):
        arm = agent[k]
        back = turn(-arm_element[arm])
        if not name.startswith(roles):
            continue
        if name.startswith("place"):
            cube = poses[env.layout.cube_body.numpy()[k // 2]]
            yaw = 2 * np.arctan2(cube[5], cube[6]) - np.pi / 2 * arm_element[arm]
            drop = env.goal_point.numpy()[w, k // 2].astype(np.float64)
            plans[arm] = pick_plan(sim, start[:22], back @ cube[:3], yaw, back @ drop)
        else:
            flap = poses[env.layout.flap_body.numpy()[k // 2]]
            box = poses[env.layout.box_body]
            frame = quat_to_matrix(box[3:])
            # The flap's hinge frame at rest, shut: its own frame at angle 0 (the hinge turns its +y up).
            side = 1.0 if k == 3 else -1.0
            hinge = box[:3] + frame @ [0.0, side * 0.12, 0.14]
            across = frame @ [0.0, -side, 0.0]
            # Arm 1's start is the flap arms' (the arms' joints map identically under the turns).
            plans[arm] = flap_plan(sim, start[22:44], back @ hinge, back @ across, back @ (frame @ [0.0, 0.0, 1.0]))
            assert np.linalg.norm(flap[:3] - hinge) < 1e-3
    return plans


def rotation_error(env):
    """The largest distance between world g and the g-th turn of world 0, over the four worlds of an
    orbit: the objects' positions (m) and the arms' joints (rad, world g's arms against g . q)."""
    poses = env.sim.body_poses().astype(np.float64)
    objects = np.concatenate([env.layout.cube_body.numpy(), env.layout.flap_body.numpy(), [env.layout.box_body]])
    q = env.sim.robot_q().astype(np.float64)
    bodies = max(np.abs(poses[g, objects, :3] - poses[0, objects, :3] @ turn(g).T).max() for g in range(1, 4))
    joints = max(np.abs(q[g] - env.symmetry.joints(g).apply(q[0])).max() for g in range(1, 4))
    return bodies, joints


def solve_from_every_rotation(stage, seed, plans=None, log=None):
    """The scripted solution in the four worlds of an orbit (world g starts as the g-th quarter turn
    of world 0, so each starts from another rotation), each arm following its own plan from its own
    world's state through the policy's action interface. Returns per world the step it succeeded at
    (None: not within the episode), the largest rotation error seen, and per step the arms' phases."""
    env = make(num_envs=4, seed=seed, orbit=True, curriculum_stage=stage)
    env.reset_orbit(seed)
    if plans is None:
        sim = planning_sim()
        plans = [plan_world(env, sim, w) for w in range(4)]
    scale = env.sim.action_scale.numpy().astype(np.float64)
    agent = env.subtask_agent.numpy()
    pickers = [[agent[w, 0], agent[w, 2]] for w in range(4)]
    stops, there = np.zeros((4, 4), int), np.zeros((4, 4), int)
    released_at = [None] * 4
    succeeded, failed, worst, trace = [None] * 4, [False] * 4, (0.0, 0.0), []
    for step in range(1, env.max_episode_length + 1):
        command = env.sim.command.numpy().astype(np.float64)
        placed = env.placed.numpy()
        action = np.zeros((4, env.num_actions))
        for w in range(4):
            both_in = bool((placed[w] >= 3).all())
            out = all(plans[w][a][stops[w, a]][1] == "out" and there[w, a] > 0 for a in pickers[w])
            for arm in range(4):
                joints = slice(22 * arm, 22 * arm + 22)
                target, phase = plans[w][arm][stops[w, arm]]
                there[w, arm] = there[w, arm] + 1 if np.abs(target - command[w, joints]).max() < 1e-3 else 0
                settled = there[w, arm] > (CARRY_SETTLE if phase == "carry" else 0)
                second = arm == pickers[w][1]
                blocked = (phase == "wait" and second and (released_at[w] is None or step - released_at[w] < FALL_STEPS)
                           or phase == "hold" and not (both_in and out))
                if settled and stops[w, arm] < len(plans[w][arm]) - 1 and not blocked:
                    stops[w, arm], there[w, arm] = stops[w, arm] + 1, 0
                    target, phase = plans[w][arm][stops[w, arm]]
                if arm == pickers[w][0] and phase == "release" and released_at[w] is None:
                    released_at[w] = step
                action[w, joints] = np.clip((target - command[w, joints]) / scale[joints], -1.0, 1.0)
        _, _, dones, extras = env.step(torch.as_tensor(action, dtype=torch.float32))
        error = rotation_error(env)
        worst = (max(worst[0], error[0]), max(worst[1], error[1]))
        trace.append([[plans[w][a][stops[w, a]][1] for a in range(4)] for w in range(4)])
        if log is not None:
            log(step, env, trace[-1])
        for w in range(4):
            if succeeded[w] is None and not failed[w]:
                if bool(extras["success"][w]):
                    succeeded[w] = step
                failed[w] = bool(dones[w]) and succeeded[w] is None
        if all(s is not None or f for s, f in zip(succeeded, failed)):
            break
    return succeeded, worst, trace, plans


@pytest.fixture(scope="module")
def env():
    return make(num_envs=4, seed=3, curriculum_stage=10)


def set_objects(env, cubes, flap_angles):
    """Cubes at ``cubes`` (worlds, 2, 3), unturned and at rest, the flaps at ``flap_angles``
    (worlds, 2), the contact sensor cleared (no fingertip touches anything)."""
    sim = env.sim
    joint_q = sim.state_0.joint_q.numpy()
    for w in range(env.num_envs):
        c = w * sim.coords_per_world
        for i, cube in enumerate(env.objects.objects[:2]):
            joint_q[c + cube.coord:c + cube.coord + 7] = [*cubes[w, i], 0.0, 0.0, 0.0, 1.0]
        for f, hinge in enumerate(env.hinges):
            joint_q[c + hinge.coord] = flap_angles[w, f]
    sim.state_0.joint_q.assign(joint_q)
    sim.state_0.joint_qd.zero_()
    sim._reset_mask.assign(np.append(np.ones(env.num_envs, bool), False))
    sim._reset_q.assign(sim.robot_q())
    sim.reset_device()
    env.tip_sensor.force_matrix.zero_()
    env.tip_sensor.total_force.zero_()


def test_goal_points_turn_with_the_world(env):
    """Each cube's drop point and the waiting point are the box's start plus the configured offsets,
    turned by the world's element; world g's first cube starts in front of arm g."""
    env.reset()
    t = env.task
    for w in range(env.num_envs):
        g = int(env.element.numpy()[w])
        box = env.initial_p.numpy()[w, 2]
        for c in range(2):
            np.testing.assert_allclose(env.goal_point.numpy()[w, c], box + turn(g) @ t.drop_offsets[c], atol=1e-5)
        np.testing.assert_allclose(env.wait_point.numpy()[w], box + turn(g) @ t.wait_offset, atol=1e-5)
        first = turn(-g) @ env.initial_p.numpy()[w, 0]
        assert -0.31 < first[0] < -0.23 and abs(first[1]) < 0.06, (g, first)
        assert env.subtask_agent.numpy()[w, 0] == g


def test_the_torque_opens_a_let_go_flap_and_holds_it_at_its_stop(env):
    """A flap let go half shut swings open to its 1.9 rad stop and stays there (the last stage's
    0.25 N m against its 0.03 N m of weight); the torque follows the curriculum."""
    env.reset()
    set_objects(env, env.initial_p.numpy()[:, :2], np.full((env.num_envs, 2), 0.5))
    for _ in range(15):
        env.step(torch.zeros(env.num_envs, env.num_actions))
    q = env.sim.state_0.joint_q.numpy().reshape(env.num_envs, -1)[:, [h.coord for h in env.hinges]]
    np.testing.assert_allclose(q, 1.9, atol=0.02)
    dofs = [h.dof for h in env.hinges]
    torque = env.sim.control.joint_f.numpy().reshape(env.num_envs, -1)[:, dofs]
    np.testing.assert_allclose(torque, env.task.randomization.flap_torque[1], rtol=1e-6)
    env.set_curriculum_stage(0)
    env._task_pre_physics()
    torque = env.sim.control.joint_f.numpy().reshape(env.num_envs, -1)[:, dofs]
    np.testing.assert_allclose(torque, env.task.randomization.flap_torque[0], rtol=1e-6)
    env.set_curriculum_stage(10)


def test_success_needs_both_cubes_placed_and_both_flaps_shut_for_ten_steps(env):
    env.reset()
    n = env.num_envs
    inside = env.goal_point.numpy().copy()
    inside[:, :, 2] = 0.046  # resting on the box's floor
    shut, open_ = np.zeros((n, 2)), np.full((n, 2), [0.0, 1.0])
    outside = inside + np.array([0.0, 0.0, 0.3])
    for cubes, flaps, succeeds in ((inside, shut, True), (inside, open_, False), (outside, shut, False)):
        set_objects(env, cubes, flaps)
        env.placed.zero_()
        env.success_steps.zero_()
        env.episode_length.zero_()
        # The first cube counts as placed after 3 steps, the second (which waits for it) 2 steps later.
        steps = env.task.hold_steps + 4
        for step in range(1, steps + 1):
            env._task_evaluate()
            assert not env.success.numpy().any() or step == steps
        assert bool(env.success.numpy().all()) == succeeds and bool(env.terminated.numpy().all()) == succeeds
        assert bool((env.placed.numpy() >= 3).all()) == (cubes is inside)
        paid = env._terms_t[:, :, list(env.term_names).index("success")]
        assert bool((paid > 0).all()) == succeeds


@pytest.mark.slow
@pytest.mark.parametrize("stage", [0, 10])
def test_scripted_flap_arms_shut_their_flaps_from_every_rotation(stage):
    """The flap arms' part is solvable from each of C4's four rotations through the policy's action
    interface: from the ready pose each palm pushes its flap round its hinge, against the opening
    torque (the last stage's 0.25 N m at stage 10), until both are shut, well inside the episode.
    Each world plans from its own state; the four stay turned copies of one another through the
    contacts to within 2.5 cm and 0.03 rad (float32 contact solving, not bitwise symmetric)."""
    shut, worst = shut_the_flaps_from_every_rotation(stage, seed=0)
    assert all(s is not None and s <= 60 for s in shut), shut
    assert worst[0] < 0.025 and worst[1] < 0.03, worst


@pytest.mark.slow
@pytest.mark.parametrize("stage, seed", [(0, 0), (10, 0)])
def test_a_scripted_solution_succeeds_from_every_rotation(stage, seed):
    """The task is solvable from each of C4's four rotations through the policy's own action
    interface: the pickers carry their cubes over the open flaps into the box (the second waits over
    its side until the first has dropped), step out of the way, and the flap arms push their flaps
    shut against the opening torque, for the 10 steps success needs, inside the 200-step episode
    (steps 153-154 from the four rotations, at stage 0 and at stage 10: poses, masses, friction,
    pushes and the torque from their full ranges). Each world plans from its own state; the dropped
    cubes' bounces are chaotic, so the worlds are not held to one another here (the flap arms' are)."""
    succeeded, _, trace, _ = solve_from_every_rotation(stage, seed)
    assert all(s is not None for s in succeeded), (succeeded, trace[-1])


def shut_the_flaps_from_every_rotation(stage, seed):
    """The flap arms' half of the scripted solution in the four worlds of an orbit, the pickers
    still: from their ready poses each pushes its flap shut against the opening torque. Returns per
    world the first step both flaps were shut (None: not within 100 steps) and the largest rotation
    error seen."""
    env = make(num_envs=4, seed=seed, orbit=True, curriculum_stage=stage)
    env.reset_orbit(seed)
    sim = planning_sim()
    plans = [plan_world(env, sim, w, roles=("flap",)) for w in range(4)]
    scale = env.sim.action_scale.numpy().astype(np.float64)
    hinges = [h.coord for h in env.hinges]
    stops, shut, worst = np.zeros((4, 4), int), [None] * 4, (0.0, 0.0)
    for step in range(1, 101):
        command = env.sim.command.numpy().astype(np.float64)
        action = np.zeros((4, env.num_actions))
        for w in range(4):
            for arm, plan in enumerate(plans[w]):
                if plan is None:
                    continue
                joints = slice(22 * arm, 22 * arm + 22)
                if np.abs(plan[stops[w, arm]][0] - command[w, joints]).max() < 1e-3:
                    stops[w, arm] = min(stops[w, arm] + 1, len(plan) - 1)
                action[w, joints] = np.clip((plan[stops[w, arm]][0] - command[w, joints]) / scale[joints], -1.0, 1.0)
        env.step(torch.as_tensor(action, dtype=torch.float32))
        error = rotation_error(env)
        worst = (max(worst[0], error[0]), max(worst[1], error[1]))
        angles = env.sim.state_0.joint_q.numpy().reshape(4, -1)[:, hinges]
        for w in range(4):
            if shut[w] is None and (angles[w] < env.task.flap_shut).all():
                shut[w] = step
        if all(s is not None for s in shut):
            break
    return shut, worst


def test_a_partial_env_table_keeps_the_tasks_episode_settings_and_pyramidal_cones_are_refused():
    """[task_config.env] num_envs = 8 keeps the task's elliptic cones, its resets spread over the
    four rotations and its episode length; a pyramidal cone, which breaks the quarter turn's
    symmetry, is refused by name before anything is built."""
    from symdex.config import from_dict

    cfg = from_dict(FourArmBoxConfig, {"env": {"num_envs": 8, "sim": {"decimation": 4}}})
    assert cfg.env.num_envs == 8 and cfg.env.sim.decimation == 4
    assert cfg.env.sim.solver.cone == "elliptic" and cfg.env.mirror_probability == 0.75
    assert cfg.env.episode_length == 200
    pyramidal = from_dict(FourArmBoxConfig, {"env": {"sim": {"solver": {"cone": "pyramidal"}}}})
    with pytest.raises(ValueError, match=r"needs env.sim.solver.cone = \"elliptic\""):
        FourArmBoxEnv(pyramidal)


def test_the_dashboard_shows_the_task_as_four_turned_worlds_with_their_rotation_error():
    """The dashboard's task view of this task: one world per rotation, subtasks handed on arm by arm,
    and under turned random actions a rotation error of round-off size."""
    from symdex.dashboard.task import TaskRollout

    rollout = TaskRollout(make(num_envs=4, orbit=True), task="four_arm_box")
    rollout.set_action_mode("random, mirrored")
    frames = [rollout.reset(3)] + [rollout.step() for _ in range(2)]
    assert frames[0].body_q.shape[0] == 4
    assert all(f.mirror.joints < 1e-3 and f.mirror.bodies < 1e-3 for f in frames), [f.mirror for f in frames]
    assert "| s0 | arm0 | arm1 | arm2 | arm3 |" in frames[0].assignment, frames[0].assignment
