"""The shared reward and observation terms (symdex.kernels.terms) against NumPy references."""

import numpy as np
import pytest
import warp as wp

from symdex.kernels import terms
from symdex.kernels.state import SimView
from symdex.tasks.rewards import Penalty, RewardTable, RewardTerm

RNG = np.random.default_rng(7)


def rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def angle(a, b):
    return np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))


@wp.kernel
def _geometry_terms(points: wp.array(dtype=wp.vec3), rotations: wp.array(dtype=wp.mat33), out: wp.array2d(dtype=float)):
    i = wp.tid()
    distance, angle = terms.frame_alignment(points[4 * i], rotations[2 * i], points[4 * i + 1], rotations[2 * i + 1])
    out[i, 0] = distance
    out[i, 1] = angle
    out[i, 2] = terms.goal_progress(points[4 * i + 2], points[4 * i + 3], points[4 * i])
    axis = wp.normalize(points[4 * i + 2])
    goal_axis = wp.normalize(points[4 * i + 3])
    out[i, 3] = terms.axis_alignment(axis, goal_axis)
    out[i, 4] = terms.lift_fraction(points[4 * i][2], 0.05, 0.2, 0.05)
    out[i, 5] = terms.axis_agreement(axis, goal_axis)


def test_geometric_terms_match_numpy():
    n = 64
    points = RNG.uniform(-0.3, 0.3, (4 * n, 3))
    rotations = np.stack([rotation(RNG) for _ in range(2 * n)])
    out = wp.zeros((n, 6), dtype=float)
    wp.launch(_geometry_terms, dim=n, inputs=[wp.array(points, dtype=wp.vec3), wp.array(rotations, dtype=wp.mat33)],
              outputs=[out])
    got = out.numpy()
    for i in range(n):
        p, target, goal, start = points[4 * i:4 * i + 4]
        np.testing.assert_allclose(got[i, 0], np.linalg.norm(p - target), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got[i, 1], angle(rotations[2 * i], rotations[2 * i + 1]), atol=2e-3)
        progress = max(np.linalg.norm(goal - start) - np.linalg.norm(goal - p), 0.0)
        np.testing.assert_allclose(got[i, 2], progress, rtol=1e-5, atol=1e-6)
        cos = np.dot(goal / np.linalg.norm(goal), start / np.linalg.norm(start))
        np.testing.assert_allclose(got[i, 3], np.sqrt(2) * max(cos, 0.0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got[i, 5], np.sqrt(2) * (1.0 + cos) / 2.0, rtol=1e-5, atol=1e-6)
        z = p[2]
        lift = 0.0 if z >= 0.25 else np.clip((z - 0.05) / (0.25 - 0.05), 0.0, 1.0)
        np.testing.assert_allclose(got[i, 4], lift, rtol=1e-5, atol=1e-6)


@wp.kernel
def _noisy_positions(points: wp.array(dtype=wp.vec3), scale: float, out: wp.array2d(dtype=wp.vec3)):
    """Three objects' noise from one state, as an observation kernel draws it, then the state's next
    draw in the last column (what the joints' noise would start from)."""
    i = wp.tid()
    rng = wp.rand_init(11, i)
    first, rng = terms.noisy_position(points[i], scale, rng)
    second, rng = terms.noisy_position(points[i], scale, rng)
    on_table, rng = terms.noisy_table_position(points[i], scale, rng)
    out[i, 0] = first
    out[i, 1] = second
    out[i, 2] = on_table
    out[i, 3] = wp.vec3(wp.randf(rng), 0.0, 0.0)


def test_object_noise_is_uniform_within_its_half_width_and_each_draw_carries_the_state_on():
    """Each call adds noise of at most ``scale`` an axis (the table's version none on z) and returns
    the state after its draws, so objects observed one after another draw apart, and what follows
    them (the joints' noise) does not repeat theirs."""
    n, scale = 256, 0.02
    points = RNG.uniform(-0.3, 0.3, (n, 3)).astype(np.float32)
    out = wp.zeros((n, 4), dtype=wp.vec3)
    wp.launch(_noisy_positions, dim=n, inputs=[wp.array(points, dtype=wp.vec3), scale], outputs=[out])
    got = out.numpy()
    noise = got[:, :3] - points[:, None, :]
    assert np.abs(noise).max() <= scale * (1 + 1e-5) and np.abs(noise).max() > 0.95 * scale
    np.testing.assert_array_equal(noise[:, 2, 2], np.zeros(n, dtype=np.float32))
    assert np.abs(noise[:, 0] - noise[:, 1]).min() > 0.0  # the second object's draw is not the first's
    assert abs(np.mean(noise[:, :2]) / scale) < 0.05  # centred, as U(-scale, scale) is
    following = got[:, 3, 0]
    assert len(np.unique(following)) == n and not np.isin(following, (noise[:, 0] / scale + 1) / 2).any()


@wp.kernel
def _force_terms(total: wp.array(dtype=wp.vec3), matrix: wp.array2d(dtype=wp.vec3), threshold: float,
                 out: wp.array2d(dtype=float)):
    i = wp.tid()
    out[i, 0] = terms.any_link_contact(total, 4 * i, 4, threshold)
    out[i, 1] = float(terms.grasped(matrix, 4 * i, 1, threshold))
    out[i, 2] = float(terms.released(matrix, 4 * i, 1, threshold))
    out[i, 3] = terms.touches_other_than(matrix, total, 4 * i, 1, threshold)
    out[i, 4] = float(terms.hold_count(i, total[4 * i][0] > 0.0))


def random_forces(n, rng):
    magnitudes = rng.choice([0.0, 0.5, 2.0], size=(n, 4))
    directions = rng.normal(size=(n, 4, 3))
    return magnitudes[..., None] * directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def test_contact_terms_match_numpy():
    """Four fingertips per case: their total contact forces, and a sensor matrix whose column 1
    holds the force from the object (column 0, another counterpart, must not count)."""
    n = 300
    total, on_object, on_other = (random_forces(n, RNG) for _ in range(3))
    matrix = np.stack([on_other, on_object], axis=2).reshape(4 * n, 2, 3)
    out = wp.zeros((n, 5), dtype=float)
    wp.launch(_force_terms, dim=n, inputs=[wp.array(total.reshape(-1, 3), dtype=wp.vec3),
                                           wp.array(matrix, dtype=wp.vec3), 1.0], outputs=[out])
    got = out.numpy()
    pressing = np.linalg.norm(on_object, axis=-1) > 1.0
    touched = np.linalg.norm(total, axis=-1) > 1.0
    np.testing.assert_array_equal(got[:, 0], touched.any(axis=1))
    np.testing.assert_array_equal(got[:, 1], pressing[:, 3] & pressing[:, :3].any(axis=1))  # thumb + a finger
    np.testing.assert_array_equal(got[:, 2], ~pressing.any(axis=1))
    np.testing.assert_array_equal(got[:, 3], (touched & ~pressing).any(axis=1))
    np.testing.assert_array_equal(got[:, 4], np.where(total[:, 0, 0] > 0, np.arange(n) + 1, 0))
    for column in range(1, 4):
        assert 0 < got[:, column].sum() < n  # both outcomes occur


@wp.kernel
def _view_terms(view: SimView, tips: wp.array(dtype=int), target: wp.vec3, palm_body: int,
                actions: wp.array2d(dtype=float), out: wp.array2d(dtype=float), obs: wp.array2d(dtype=float)):
    w, agent = wp.tid()
    out[w * 2 + agent, 0] = terms.hand_joint_power(view, w, agent)
    out[w * 2 + agent, 1] = terms.weighted_fingertip_reach(view, w, tips, 4 * agent, target, 1.5)
    rng = wp.rand_init(0)
    d = view.agent_dofs  # ARM_TERMS then LAST_ACTION, as every task's layout starts
    terms.write_arm_block(view, obs, w * 2 + agent, 0, 3, 12, 12 + d, w, agent, palm_body, 0.0, rng)
    terms.write_arm_actions(actions, obs, w * 2 + agent, 12 + 2 * d, w, agent, d)


def test_terms_that_read_the_simulation_match_numpy(tabletop):
    """Joint power, fingertip reach and the arm's observation block, on the tabletop scene at random
    joint states, against the same quantities computed from the NumPy copies of the state."""
    sim = tabletop
    n, d = sim.num_worlds, sim.robot_dofs
    lower, upper = sim.joint_limits()
    q = RNG.uniform(np.maximum(lower, -2), np.minimum(upper, 2), (n, d))
    sim.reset(np.ones(n, bool), q, RNG.normal(size=(n, d)))
    target_q = sim.control.joint_target_q.numpy()
    target_q[sim._robot_coords] += RNG.normal(scale=0.1, size=(n, d))
    sim.control.joint_target_q.assign(target_q)
    view = sim.view()
    tips = [b for r in sim.robots for b in r.fingertip_bodies]
    target = np.array([0.1, 0.05, 0.2])
    actions = RNG.uniform(-1, 1, (n, d))
    out = wp.zeros((2 * n, 2), dtype=float)
    obs = wp.zeros((2 * n, 12 + 3 * 22), dtype=float)
    wp.launch(_view_terms, dim=(n, 2), inputs=[view, wp.array(tips, dtype=int), wp.vec3(*target),
                                              sim.robots[0].palm_body, wp.array(actions, dtype=float)],
              outputs=[out, obs])
    joint_q, joint_qd = sim.state_0.joint_q.numpy(), sim.state_0.joint_qd.numpy()
    ke, kd = sim.model.joint_target_ke.numpy(), sim.model.joint_target_kd.numpy()
    body_q = sim.state_0.body_q.numpy().reshape(n, sim.bodies_per_world, 7)
    for w in range(n):
        for agent in range(2):
            hand = np.arange(agent * 22 + 6, agent * 22 + 22)
            qi, vi = sim._robot_coords[w, hand], sim._robot_dofs[w, hand]
            torque = ke[vi] * (target_q[qi] - joint_q[qi]) - kd[vi] * joint_qd[vi]
            np.testing.assert_allclose(out.numpy()[w * 2 + agent, 0], np.abs(torque * joint_qd[vi]).sum(), rtol=1e-4)
            tip_p = body_q[w, tips[4 * agent:4 * agent + 4], :3]
            weights = np.array([1.0, 1.0, 1.0, 1.5])
            reach = 1.0 / np.mean(weights * np.linalg.norm(target - tip_p, axis=1))
            np.testing.assert_allclose(out.numpy()[w * 2 + agent, 1], reach, rtol=1e-4)
            row = obs.numpy()[w * 2 + agent]
            palm = body_q[w, sim.robots[0].palm_body]
            np.testing.assert_allclose(row[:3], palm[:3], atol=1e-6)
            own = np.arange(agent * 22, agent * 22 + 22)
            normalised = 2 * (joint_q[sim._robot_coords[w, own]] - lower[own]) / (upper[own] - lower[own]) - 1
            np.testing.assert_allclose(row[12:34], normalised, atol=1e-5)
            np.testing.assert_allclose(row[34:56], joint_qd[sim._robot_dofs[w, own]], atol=1e-6)
            np.testing.assert_allclose(row[56:78], actions[w, own], atol=1e-7)


def test_a_reward_table_makes_the_config_weights_and_columns():
    table = RewardTable(RewardTerm("reach", 0.5), RewardTerm("collision", Penalty(-1.0, -100.0)),
                        RewardTerm("wait", 3.0, subtasks=("second",)))
    config = table.config_class("ToyRewards", "toy")
    default, custom = config(), config(reach=2.0)
    subtasks = ("first", "second")
    np.testing.assert_allclose(table.weights(default, 0, subtasks), [[0.5, -1.0, 0.0], [0.5, -1.0, 3.0]])
    np.testing.assert_allclose(table.weights(custom, 10, subtasks)[:, :2], [[2.0, -100.0]] * 2)
    np.testing.assert_allclose(table.weights(default, 5, subtasks)[:, 1], [-10.0, -10.0])
    assert table.columns("reach", "collision", "wait") == (0, 1, 2)
    with pytest.raises(ValueError, match=r"name subtasks \['second'\]"):
        table.weights(default, 0, ("first", "other"))
    with pytest.raises(ValueError, match="columns asked for"):
        table.columns("collision", "reach", "wait")
    with pytest.raises(ValueError, match="distinct names"):
        RewardTable(RewardTerm("reach", 1.0), RewardTerm("reach", 2.0))


def test_the_view_stays_on_the_live_state_across_steps(tabletop):
    """The view is built once: after a policy step (its substeps swap the state buffers) the
    simulation's state is in the buffers the view points at."""
    view = tabletop.view()
    tabletop.step(np.zeros((tabletop.num_worlds, tabletop.robot_dofs)))
    for name in ("body_q", "body_qd", "joint_q", "joint_qd"):
        assert getattr(view, name).ptr == getattr(tabletop.state_0, name).ptr, name
