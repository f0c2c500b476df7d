"""The four-arm box task: its observations against a NumPy reference, its flaps and rules, and a
scripted solution that succeeds from each of the four rotations (C4), with the worlds staying rotated
copies of one another through the contacts."""

import dataclasses

import numpy as np
import pytest
import torch

from symdex.sim.simulation import SimConfig, Simulation, SolverConfig
from symdex.sim.symmetry import rotation_matrices
from symdex.tasks.four_arm_box import FLAP_POINT, FourArmBoxConfig, FourArmBoxEnv, four_arm_env
from symdex.tasks.four_arm_box.kernels import PICK, PLACED_STEPS
from symdex.tasks.four_arm_box.scene import FLAP_OPEN
from symdex.tasks.four_arm_box.script import plan_world, scripted_solution, turn
from holding import assert_finishing_outweighs_holding
from physics import FAST_SIM

# The fast physics the GPU configs train on, with the task's elliptic cones and contact capacity.
_TASK_SIM = four_arm_env().sim
_TASK_SOLVER = _TASK_SIM.solver
PHYSICS = {"default": _TASK_SIM,
           "fast": dataclasses.replace(FAST_SIM, solver=dataclasses.replace(
               FAST_SIM.solver, cone=_TASK_SOLVER.cone, nconmax=_TASK_SOLVER.nconmax, njmax=_TASK_SOLVER.njmax))}


def make(**env):
    return FourArmBoxEnv(FourArmBoxConfig(env=dataclasses.replace(four_arm_env(), **env)))


def planning_sim():
    """One world of the scene for the IK (arm 0's kinematics; every arm's are its turned copy)."""
    return Simulation(SimConfig(scene="four_arm_box", num_worlds=1, solver=SolverConfig(cone="elliptic")))


def rotation_error(env):
    """The largest distance between world g and the g-th turn of world 0, over the four worlds of an
    orbit: the objects' positions (m) and the arms' joints (rad, world g's arms against g . q)."""
    poses = env.sim.body_poses().astype(np.float64)
    objects = np.concatenate([env.layout.cube_body.numpy(), env.layout.flap_body.numpy(), [env.layout.box_body]])
    q = env.sim.robot_q().astype(np.float64)
    bodies = max(np.abs(poses[g, objects, :3] - poses[0, objects, :3] @ turn(g).T).max() for g in range(1, 4))
    joints = max(np.abs(q[g] - env.symmetry.joints(g).apply(q[0])).max() for g in range(1, 4))
    return bodies, joints


def solve_from_every_rotation(stage, seed, physics="default"):
    """The scripted solution in the four worlds of an orbit (world g starts as the g-th quarter turn
    of world 0, so each starts from another rotation), each arm following its own plan from its own
    world's state through the policy's action interface. Returns per world the step it succeeded at
    (None: not within the episode), the largest rotation error seen, and per step the arms' phases;
    where a world succeeded, finishing pays more than holding its last state unfinished would
    (tests/holding.py)."""
    env = make(num_envs=4, seed=seed, orbit=True, curriculum_stage=stage, sim=PHYSICS[physics])
    env.reset_orbit(seed)
    sim = planning_sim()
    followers = [scripted_solution(env, w, sim) for w in range(4)]
    succeeded, failed, worst, trace, paid = [None] * 4, [False] * 4, (0.0, 0.0), [], []
    for step in range(1, env.max_episode_length + 1):
        actions = np.stack([follower.action() for follower in followers])
        _, _, dones, extras = env.step(torch.as_tensor(actions, dtype=torch.float32))
        paid.append(env.terms.numpy().copy())
        error = rotation_error(env)
        worst = (max(worst[0], error[0]), max(worst[1], error[1]))
        trace.append([follower.phases for follower in followers])
        for w in range(4):
            if succeeded[w] is None and not failed[w]:
                if bool(extras["success"][w]):
                    succeeded[w] = step
                failed[w] = bool(dones[w]) and succeeded[w] is None
        if all(s is not None or f for s, f in zip(succeeded, failed)):
            break
    for w, step in enumerate(succeeded):
        if step is not None:
            assert_finishing_outweighs_holding(env, np.asarray(paid)[:step, w])
    return succeeded, worst, trace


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


def reference_terms(env, w, k):
    """Subtask k's observation terms in world w by name, from the NumPy copies of the state (no
    noise: stage 0)."""
    sim, layout, d = env.sim, env.layout, env.agent_action_dim
    body_q = sim.body_poses()[w].astype(np.float64)
    agent = int(env.subtask_agent.numpy()[w, k])
    own = np.arange(agent * d, agent * d + d)
    lower, upper = sim.joint_limits()
    joint_q, joint_qd = sim.state_0.joint_q.numpy(), sim.state_0.joint_qd.numpy()
    flaps = 2 * joint_q[w * sim.coords_per_world + layout.flap_coord.numpy()] / layout.flap_open - 1
    placed = env.placed.numpy()[w] >= PLACED_STEPS
    palm, box = body_q[sim.robots[agent].palm_body], body_q[layout.box_body]
    cubes = body_q[layout.cube_body.numpy(), :3]
    params = env.object_params.numpy()[w]
    terms = {"palm_position": palm[:3], "palm_rotation": rotation_matrices(palm[3:]).ravel(),
             "joint_position": 2 * (joint_q[sim._robot_coords[w, own]] - lower[own]) / (upper[own] - lower[own]) - 1,
             "joint_velocity": joint_qd[sim._robot_dofs[w, own]], "box_position": box[:3],
             "last_action": env.last_actions.numpy()[w, own],
             "cube_a_position": cubes[0], "cube_b_position": cubes[1],
             "box_rotation": rotation_matrices(box[3:]).ravel(),
             "flap_a_angle": flaps[0], "flap_b_angle": flaps[1], "first_placed": placed[0], "second_placed": placed[1],
             "cube_a_mass": params[0], "cube_b_mass": params[1], "friction": params[-1]}
    item = int(layout.item.numpy()[k])
    if layout.role.numpy()[k] == PICK:
        terms["cube_position"] = cubes[item]
        waits = item == 1 and not placed[0]
        terms["goal_point"] = env.wait_point.numpy()[w] if waits else env.goal_point.numpy()[w, item]
    else:
        flap = body_q[layout.flap_body.numpy()[item]]
        terms["flap_point"] = flap[:3] + rotation_matrices(flap[3:]) @ FLAP_POINT
        terms["flap_angle"] = flaps[item]
        terms["cubes_placed"] = placed.all()
    return {name: np.clip(np.atleast_1d(np.asarray(value, np.float64)), -env.cfg.obs_clip, env.cfg.obs_clip)
            for name, value in terms.items()}


def test_observations_match_the_numpy_reference(env):
    """Every term of every subtask's policy and critic rows, by name, after a step of random actions
    (the arms moving, the flaps' angles set apart) with the counters at each of their cases: no
    cube placed, the first, both, the first still counting."""
    env.set_curriculum_stage(0)
    env.reset()
    set_objects(env, env.initial_p.numpy()[:, :2], np.random.default_rng(2).uniform(0.0, 1.5, (env.num_envs, 2)))
    env.step(torch.as_tensor(np.random.default_rng(1).uniform(-1, 1, (env.num_envs, env.num_actions)),
                             dtype=torch.float32))
    env.placed.assign(np.array([[0, 0], [PLACED_STEPS, 0], [PLACED_STEPS, PLACED_STEPS], [1, 0]], np.int32))
    env._task_observations(env.obs, env.critic)
    obs = env.get_observations()
    for k, spec in enumerate(env.subtasks):
        for kind, layout in zip(("policy", "critic"), env.layouts(spec.name)):
            row = obs[spec.name][kind].numpy()
            for w in range(env.num_envs):
                expected = reference_terms(env, w, k)
                for name, columns in layout.offsets(env.agent_action_dim).items():
                    np.testing.assert_allclose(row[w, columns], expected[name], atol=2e-5,
                                               err_msg=f"{spec.name}'s {kind} {name}, world {w}")
    env.set_curriculum_stage(10)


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
    np.testing.assert_allclose(q, FLAP_OPEN, atol=0.02)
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
@pytest.mark.parametrize("physics", ["default", "fast"])
@pytest.mark.parametrize("stage", [0, 10])
def test_scripted_flap_arms_shut_their_flaps_from_every_rotation(stage, physics):
    """The flap arms' part is solvable from each of C4's four rotations through the policy's action
    interface: from the ready pose each palm pushes its flap round its hinge, against the opening
    torque (the last stage's 0.25 N m at stage 10), until both are shut, well inside the episode.
    Each world plans from its own state; the four stay turned copies of one another through the
    contacts to within 2.5 cm and 0.03 rad (float32 contact solving, not bitwise symmetric)."""
    shut, worst = shut_the_flaps_from_every_rotation(stage, seed=0, physics=physics)
    assert all(s is not None and s <= 60 for s in shut), shut
    assert worst[0] < 0.025 and worst[1] < 0.03, worst


@pytest.mark.slow
@pytest.mark.parametrize("physics", ["default", "fast"])
@pytest.mark.parametrize("stage, seed", [(0, 0), (10, 0)])
def test_a_scripted_solution_succeeds_from_every_rotation(stage, seed, physics):
    """The task is solvable from each of C4's four rotations through the policy's own action
    interface: the pickers carry their cubes over the open flaps into the box (the second waits over
    its side until the first has dropped), step out of the way, and the flap arms push their flaps
    shut against the opening torque, for the 10 steps success needs, inside the 200-step episode
    (steps 153-154 from the four rotations, at stage 0 and at stage 10: poses, masses, friction,
    pushes and the torque from their full ranges). Each world plans from its own state; the dropped
    cubes' bounces are chaotic, so the worlds are not held to one another here (the flap arms' are)."""
    succeeded, _, trace = solve_from_every_rotation(stage, seed, physics)
    assert all(s is not None for s in succeeded), (succeeded, trace[-1])


def shut_the_flaps_from_every_rotation(stage, seed, physics="default"):
    """The flap arms' half of the scripted solution in the four worlds of an orbit, the pickers
    still: from their ready poses each pushes its flap shut against the opening torque. Returns per
    world the first step both flaps were shut (None: not within 100 steps) and the largest rotation
    error seen."""
    env = make(num_envs=4, seed=seed, orbit=True, curriculum_stage=stage, sim=PHYSICS[physics])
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
