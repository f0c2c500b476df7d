"""Table-clean's kernels against NumPy references, its goal points and counters, and its success rule."""

import numpy as np
import pytest
import torch

from symdex.sim.scene_description import CLEARANCE
from symdex.sim.simulation import SimConfig, Simulation
from symdex.sim.symmetry import rotation_matrices as quat_to_matrix
from symdex.tasks.base import EnvConfig
from symdex.tasks.scripting import follow_plans
from symdex.tasks.table_clean import TableCleanConfig, TableCleanEnv
from symdex.tasks.table_clean.scene import CUBE_HALF, TOTE_WALL
from symdex.tasks.table_clean.script import scripted_solution
from symdex.tasks.table_clean.kernels import PLACED_STEPS
from physics import FAST_SIM, one_world
from world_state import write_worlds, yaw_quat


@pytest.fixture(scope="module")
def env() -> TableCleanEnv:
    return TableCleanEnv(TableCleanConfig(env=EnvConfig(num_envs=4, seed=3)))


def set_state(env, q, object_p, object_yaw, element, last_actions=None):
    """Robot joints, the three objects' poses (cube_a, cube_b, tote), group elements; then FK."""
    sim = env.sim
    joint_q = sim.state_0.joint_q.numpy()
    for w in range(env.num_envs):
        for i, obj in enumerate(env.objects.objects):
            c = w * sim.coords_per_world + obj.coord
            joint_q[c:c + 7] = [*object_p[w, i], *yaw_quat(object_yaw[w, i])]
    write_worlds(env, q, joint_q, element, last_actions)


def random_state(env, seed):
    rng = np.random.default_rng(seed)
    n = env.num_envs
    lower, upper = env.sim.joint_limits()
    q = rng.uniform(np.maximum(lower, -np.pi), np.minimum(upper, np.pi), (n, env.num_actions))
    p = np.stack([rng.uniform([0.0, -0.45, 0.04], [0.25, 0.45, 0.4], (n, 3)) for _ in range(3)], axis=1)
    p[:, 2, 2] = CLEARANCE  # the tote on the table
    return q, p, rng.uniform(-1.5, 1.5, (n, 3)), np.array([0, 1, 1, 0]), rng.uniform(-1, 1, (n, env.num_actions))


def test_observations_match_the_numpy_reference(env):
    d = env.agent_action_dim
    for seed in range(2):
        q, p, yaw, element, actions = random_state(env, seed)
        set_state(env, q, p, yaw, element, actions)
        env.tote_point.assign((p[:, 2] + [0, 0, 0.3]).astype(np.float32))
        env.wait_point.assign((p[:, 2] + [0.0, 0.2, 0.3] * np.where(element[:, None] == 1, [1, -1, 1], 1))
                              .astype(np.float32))
        placed = np.array([[0, 0], [PLACED_STEPS, 0], [PLACED_STEPS, PLACED_STEPS], [1, 0]], np.int32)
        env.placed.assign(placed)
        env._task_observations(env.obs, env.critic)
        obs = env.get_observations()
        sim = env.sim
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
                            joint_qd[sim._robot_dofs[w, own]], p[w, k], p[w, 2]]
                if k == 1:
                    first_done = placed[w, 0] >= PLACED_STEPS
                    expected.append(env.tote_point.numpy()[w] if first_done else env.wait_point.numpy()[w])
                expected.append(actions[w, own])
                np.testing.assert_allclose(obs[name]["policy"][w].numpy(), np.concatenate(expected), atol=2e-5)


def test_goal_points_follow_the_tote_and_the_group_element():
    """T is 0.3 m over the tote's start; W 0.2 m to the second arm's side of it: +y in an
    untransformed world, -y in a mirrored one."""
    env = TableCleanEnv(TableCleanConfig(env=EnvConfig(num_envs=16, seed=2, curriculum_stage=10)))
    tote = env.initial_p.numpy()[:, 2]
    element = env._element_t.numpy()
    assert 0 < element.sum() < 16
    np.testing.assert_allclose(env.tote_point.numpy(), tote + [0, 0, 0.3], atol=1e-6)
    side = np.where(element == 1, -1.0, 1.0)
    np.testing.assert_allclose(env.wait_point.numpy(), tote + np.column_stack([0 * side, 0.2 * side, 0.3 + 0 * side]),
                               atol=1e-6)
    assert np.abs(tote[:, 1]).max() <= 0.05 + 1e-6  # the tote moves towards the first arm at most 5 cm


def test_cubes_start_on_their_subtasks_arm_side_and_rest_on_the_table():
    env = TableCleanEnv(TableCleanConfig(env=EnvConfig(num_envs=16, seed=4, curriculum_stage=10)))
    for _ in range(3):
        env.reset()
        start = env.initial_p.numpy()
        first_arm_y = np.where(env._element_t.numpy() == 1, 1.0, -1.0)  # the right arm (y < 0) holds "first" unmirrored
        assert np.all(start[:, 0, 1] * first_arm_y > 0.2) and np.all(start[:, 1, 1] * first_arm_y < -0.2)
        np.testing.assert_allclose(start[:, :2, 2], CUBE_HALF + CLEARANCE, atol=1e-6)


def place(env, inside, released_hands=True):
    """Both cubes in the tote (inside) or cube_b beside it, hands away from everything."""
    n = env.num_envs
    q = np.tile(np.clip(env.sim.default_q, *env.sim.joint_limits()), (n, 1))
    tote = np.array([0.10, 0.0, CLEARANCE])
    on_floor = CUBE_HALF + TOTE_WALL + CLEARANCE  # above the tote's origin
    cube_a = tote + [0.0, -0.045, on_floor]
    cube_b = tote + [0.0, 0.045, on_floor] if inside else np.array([0.10, 0.35, CUBE_HALF + CLEARANCE])
    p = np.tile(np.stack([cube_a, cube_b, tote]), (n, 1, 1))
    set_state(env, q, p, np.zeros((n, 3)), np.zeros(n, int))
    env.tote_point.assign(np.tile(tote + [0, 0, 0.3], (n, 1)).astype(np.float32))
    env.episode_length.zero_()
    env.success_steps.zero_()
    env.tip_sensor.force_matrix.zero_()
    env.tip_sensor.total_force.zero_()


def test_success_needs_both_cubes_in_the_tote_for_five_steps(env):
    place(env, inside=True)
    for step in range(1, env.task.hold_steps + 3):
        env._task_evaluate()
        assert bool(env.success.numpy().all()) == (step >= env.task.hold_steps)
        assert not env.terminated.numpy().any()  # no success termination: the flag at the episode's end counts
    place(env, inside=False)
    for _ in range(env.task.hold_steps + 3):
        env._task_evaluate()
    assert not env.success.numpy().any()


def test_a_cube_counts_as_placed_after_its_visit_and_the_bonus_is_paid_once(env):
    """The release's counters: a cube counts while released near the tote, low, after visiting the
    tote point; the second only once the first has counted 3 times; the bonus on the 3rd count."""
    place(env, inside=True)
    env.visited.assign(np.ones((env.num_envs, 2), np.int32))
    env.placed.zero_()
    paid = []
    for _ in range(6):
        env._task_evaluate()
        paid.append(env._terms_t[0, :, env.term_names.index("placed")].numpy().copy())
    placed = env.placed.numpy()[0]
    assert placed.tolist() == [6, 4]  # the second counts from the step the first reaches 3
    weight = env.task.rewards.placed
    np.testing.assert_allclose([p[0] for p in paid], [0, 0, weight, 0, 0, 0])
    np.testing.assert_allclose([p[1] for p in paid], [0, 0, 0, 0, weight, 0])
    env.visited.zero_()
    env.placed.zero_()
    env._task_evaluate()
    assert not env.placed.numpy().any()  # never visited: nothing counts


def test_zero_actions_earn_only_the_reach_term(env):
    """From the start pose with nothing happening, only the dense reach reward is paid."""
    env.reset()
    for _ in range(3):
        _, rewards, _, _ = env.step(torch.zeros(env.num_envs, env.num_actions))
    terms = env._terms_t.numpy()
    reach = env.term_names.index("reach")
    assert np.all(terms[:, :, reach] > 0)
    others = [i for i, t in enumerate(env.term_names) if t not in ("reach", "energy")]
    np.testing.assert_array_equal(terms[:, :, others], 0.0)


def lift_fraction(z, z0, goal_z, margin=0.05):
    top = goal_z + margin
    return 0.0 if z >= top else float(np.clip((z - z0) / (top - z0), 0.0, 1.0))


def reference_rewards(env, w, k):
    """The table-clean reward terms of subtask k in world w from NumPy copies of the kernel's inputs."""
    sim, cfg = env.sim, env.task
    agent = int(env.subtask_agent[w, k])
    body_q = sim.body_poses().astype(np.float64)[w]
    cube = body_q[env.layout.cube_body.numpy()[k], :3]
    tips = env.tips.numpy()[4 * agent:4 * agent + 4]
    rows = slice((w * 2 + agent) * 4, (w * 2 + agent) * 4 + 4)
    column = env.layout.cube_column.numpy()[k]
    on_cube = np.linalg.norm(env.tip_sensor.force_matrix.numpy()[rows, column], axis=-1) > cfg.contact_threshold
    touching = np.linalg.norm(env.tip_sensor.total_force.numpy()[rows], axis=-1) > cfg.contact_threshold
    holding = on_cube[3] and on_cube[:3].any()
    tote_point, wait_point = env.tote_point.numpy()[w], env.wait_point.numpy()[w]
    placed, newly = env.placed.numpy()[w], env.newly_placed.numpy()[w]
    first_done = placed[0] >= PLACED_STEPS
    goal = tote_point if first_done else wait_point
    z0 = env.initial_p.numpy()[w, k, 2]
    high = cube[2] > tote_point[2] - 0.05
    values = {
        "reach": 1.0 / np.mean([1, 1, 1, 1.5] * np.linalg.norm(cube - body_q[tips, :3], axis=1)),
        "lift": lift_fraction(cube[2], z0, tote_point[2]) if holding else 0.0,
        "to_tote": max(0.3 - np.linalg.norm(cube - tote_point), 0.0) if holding and high else 0.0,
        "to_wait": max(0.3 - np.linalg.norm(cube - goal), 0.0) if holding and cube[2] > goal[2] - 0.05 else 0.0,
        "to_tote_after_first": max(0.2 - np.linalg.norm(cube - tote_point), 0.0) if holding and high and first_done
        else 0.0,
        "placed": float(newly[k]),
        "retreat": max(0.25 - np.linalg.norm(body_q[sim.robots[agent].palm_body, :3] - env.layout.retreat.numpy()[agent]),
                       0.0) if placed[k] >= PLACED_STEPS else 0.0,
        "collision": float((touching & ~on_cube).any()),
    }
    hand = np.arange(agent * 22 + 6, agent * 22 + 22)
    qi, vi = sim._robot_coords[w, hand], sim._robot_dofs[w, hand]
    q, qd = sim.state_0.joint_q.numpy()[qi], sim.state_0.joint_qd.numpy()[vi]
    torque = sim.model.joint_target_ke.numpy()[vi] * (sim.control.joint_target_q.numpy()[qi] - q) - \
        sim.model.joint_target_kd.numpy()[vi] * qd
    values["energy"] = np.abs(torque * qd).sum()
    return env._task_weights(env.curriculum_stage)[k] * np.array([values[t] for t in env.term_names])


def test_rewards_match_the_numpy_reference(env):
    """Random states, cubes held high or low, counters in every state, fingertip forces injected
    (grasping, touching the table, nothing), in plain and mirrored worlds."""
    rng = np.random.default_rng(5)
    n = env.num_envs
    for seed in range(3):
        q, p, yaw, element, actions = random_state(env, 10 + seed)
        p[:, :2, 2] = rng.choice([0.04, 0.27, 0.33], size=(n, 2))  # on the table, near T's height, above
        p[:, :2, :2] = p[:, 2:3, :2] + rng.uniform(-0.15, 0.15, (n, 2, 2))
        set_state(env, q, p, yaw, element, actions)
        env.initial_p.assign(p.astype(np.float32))
        env.tote_point.assign((p[:, 2] + [0, 0, 0.3]).astype(np.float32))
        env.wait_point.assign((p[:, 2] + [0.0, 0.2, 0.3]).astype(np.float32))
        env.visited.assign(rng.integers(0, 2, (n, 2)).astype(np.int32))
        env.placed.assign(rng.integers(0, 5, (n, 2)).astype(np.int32))
        env.sim.step(torch.as_tensor(actions, dtype=torch.float32))  # PD torques and velocities for the energy
        matrix = rng.choice([0.0, 2.0], size=(4 * n * 2, 2, 1)) * np.array([0.0, 0.0, 1.0])
        env.tip_sensor.force_matrix.assign(matrix.astype(np.float32))
        env.tip_sensor.total_force.assign((matrix.sum(axis=1) + rng.choice([0.0, 2.0], size=(4 * n * 2, 1))
                                           * [1.0, 0.0, 0.0]).astype(np.float32))
        env._task_evaluate()
        terms = env._terms_t.numpy()
        for w in range(n):
            for k in range(env.num_subtasks):
                np.testing.assert_allclose(terms[w, k], reference_rewards(env, w, k), rtol=1e-4, atol=1e-4)


def clean_the_table(seed, stage, mirrored=False, sim=None):
    """Run the scripted solution in one world (``mirrored``: of the mirror element, the left arm
    placing first) on ``sim`` (default: the task's physics); returns the step it succeeded at (None
    if it did not) and, per step, both arms' phases, both cubes' positions and the weighted reward
    terms (subtasks, terms)."""
    env = TableCleanEnv(TableCleanConfig(env=EnvConfig(num_envs=1, seed=seed, mirror_probability=float(mirrored),
                                                       curriculum_stage=stage, sim=sim or SimConfig())))
    env.reset()
    planner = Simulation(SimConfig(scene=env.scene, num_worlds=1))
    return follow_plans(scripted_solution(env, 0, planner),
                        on_step=lambda e: (e.sim.body_poses()[0, e.layout.cube_body.numpy(), :3].round(3).tolist(),
                                           e._terms_t.numpy()[0].copy()))


# On the fast physics the GPU configs train on, the pick-and-place fails: on the box-box primitive's
# contacts between the cube and the fingers (at the task's 1/120 s with the full solver too) the
# grasp does not carry the cube through; on the convex collider with the same capped solver it
# succeeds (issue #30).
FAST_GRASP_SLIPS = pytest.mark.xfail(strict=True, reason="the grasp fails on the box-box primitive")


@pytest.mark.parametrize("physics", ["default", pytest.param("fast", marks=[pytest.mark.slow, FAST_GRASP_SLIPS])])
@pytest.mark.parametrize("seed, stage, mirrored", [  # the mirrored start and the last stage: the slow run's
    (0, 0, False), pytest.param(0, 0, True, marks=pytest.mark.slow),
    pytest.param(0, 10, False, marks=pytest.mark.slow)])
def test_a_scripted_pick_and_place_cleans_the_table_within_an_episode(seed, stage, mirrored, physics):
    """The task is solvable through the policy's own action interface: from the ready pose each hand
    grasps its cube and carries it over its half of the tote, the second waits there until the first
    cube has dropped in, and both cubes lie let go in the tote for the 5 steps success needs, inside
    the 100-step episode (stage 10: cube poses, masses, friction and pushes from their full ranges).
    The reward pays it all the way: each subtask's carry to the tote point and its bonus for the cube
    placed (the first's before the second's), then the first's retreat."""
    sim = SimConfig() if physics == "default" else one_world(FAST_SIM)
    succeeded, trace = clean_the_table(seed, stage, mirrored, sim)
    assert succeeded is not None, trace[-1][:2]
    names = TableCleanEnv.reward_table.names
    terms = np.array([t for _, (_, t) in trace])  # (steps, subtasks, terms), weighted
    placed = [np.flatnonzero(terms[:, k, names.index("placed")] > 0) for k in range(2)]
    assert [len(p) for p in placed] == [1, 1] and placed[0][0] < placed[1][0]
    assert terms[:, 0, names.index("to_tote")].max() > 0 and terms[:, 1, names.index("to_tote_after_first")].max() > 0
    assert terms[placed[0][0]:, 0, names.index("retreat")].max() > 0
