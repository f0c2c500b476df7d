"""The batched env core: resets of selected worlds, the action accumulator, views, bad input."""

import numpy as np
import pytest
import torch
import warp as wp

from symdex.sim.assets import AssetError
from symdex.sim.simulation import SimConfig, Simulation


def test_reset_touches_only_the_selected_worlds(tabletop):
    sim = tabletop
    n, d = sim.num_worlds, sim.robot_dofs
    rng = np.random.default_rng(3)
    start = np.clip(sim.default_q + rng.normal(0, 0.1, (n, d)), *sim.joint_limits())
    actions = rng.uniform(-1, 1, (3, n, d))

    def run(reset_world_1: bool) -> np.ndarray:
        sim.reset(np.ones(n, bool), start)
        sim.step(actions[0])
        if reset_world_1:
            sim.reset(np.array([False, True]), np.tile(sim.default_q, (n, 1)))
            assert np.allclose(sim.robot_q()[1], np.clip(sim.default_q, *sim.joint_limits()))
            assert np.all(sim.robot_qd()[1] == 0)
        sim.step(actions[1])
        sim.step(actions[2])
        return sim.robot_q()

    plain, with_reset = run(False), run(True)
    np.testing.assert_array_equal(plain[0], with_reset[0])  # bitwise: world 0 never saw the reset
    assert np.abs(plain[1] - with_reset[1]).max() > 1e-3


def test_reset_also_moves_the_bodies(tabletop):
    sim = tabletop
    q = np.tile(sim.default_q, (2, 1))
    q[1, 0] += 0.5
    sim.reset(np.ones(2, bool), q)
    poses = sim.body_poses()
    palm = sim.robots[0].palm_body
    assert np.linalg.norm(poses[0, palm, :3] - poses[1, palm, :3]) > 0.1


def test_accumulator_is_clamped_to_the_limits_and_does_not_wind_up(tabletop):
    sim = tabletop
    lower, upper = sim.joint_limits()
    j = 7  # right index proximal joint, range [-0.196, 1.61]
    scale = sim.action_scale.numpy()[j]
    alpha = sim.config.actions.ema_alpha
    q = np.tile(sim.default_q, (2, 1))
    q[:, j] = upper[j] - 0.01
    sim.reset(np.ones(2, bool), q)
    push = np.zeros((2, sim.robot_dofs))
    push[:, j] = 1.0
    for _ in range(20):
        sim.step(push)
    command = sim.command.numpy()
    assert command[0, j] == pytest.approx(upper[j], abs=1e-6)
    target_before = sim.control.joint_target_q.numpy()[sim._robot_coords[0, j]]
    sim.step(-push)  # one step back moves the command off the limit at once
    assert sim.command.numpy()[0, j] == pytest.approx(upper[j] - scale, abs=1e-6)
    target = sim.control.joint_target_q.numpy()[sim._robot_coords[0, j]]
    assert target == pytest.approx(alpha * (upper[j] - scale) + (1 - alpha) * target_before, abs=1e-6)


def test_action_scales_and_clip(tabletop):
    sim = tabletop
    scales = sim.action_scale.numpy()
    names = [n for r in sim.robots for n in r.joint_names]
    assert scales[names.index("joint1")] == pytest.approx(0.05)
    assert scales[names.index("jif2")] == pytest.approx(0.03)
    assert scales[names.index("jth3")] == pytest.approx(0.015)
    sim.reset(np.ones(2, bool), np.tile(sim.default_q, (2, 1)))
    big = np.zeros((2, sim.robot_dofs))
    big[:, 1] = 50.0  # clipped to 1
    sim.step(big)
    assert sim.command.numpy()[0, 1] - sim.default_q[1] == pytest.approx(0.05, abs=1e-6)


def test_torch_views_share_memory(tabletop):
    sim = tabletop
    views = sim.torch_views()
    assert views["joint_q"].shape == (2, 44) and views["body_q"].shape == (2, sim.bodies_per_world, 7)
    views["joint_q"][1, 3] = 0.123
    assert sim.state_0.joint_q.numpy()[sim._robot_coords[1, 3]] == pytest.approx(0.123)
    assert views["joint_q"].data_ptr() >= wp.to_torch(sim.state_0.joint_q).data_ptr()


def test_step_accepts_torch_and_rejects_bad_shapes(tabletop):
    sim = tabletop
    sim.step(torch.zeros(2, sim.robot_dofs))
    with pytest.raises(ValueError, match="actions must have shape"):
        sim.step(np.zeros((2, 43)))


def test_unknown_scene_has_a_clear_error():
    with pytest.raises(AssetError, match="scene 'no_such_scene' not found.*available scenes"):
        Simulation(SimConfig(scene="no_such_scene", num_worlds=1))


def test_an_odd_decimation_ends_in_the_same_state_buffers_as_it_started():
    """A captured env-step graph keeps the buffers it was recorded with, so ``simulate`` must leave
    the state in the same ``state_0`` whatever the substep count; and 3 substeps = 3 x 1 substep."""
    three = Simulation(SimConfig(scene="tabletop", num_worlds=2, decimation=3))
    one = Simulation(SimConfig(scene="tabletop", num_worlds=2, decimation=1))
    actions = np.random.default_rng(0).uniform(-1, 1, (2, three.robot_dofs)).astype(np.float32)
    state, body_q, start = three.state_0, three.state_0.body_q.ptr, three.state_0.joint_q.numpy().copy()
    three.apply_actions(wp.array(actions, dtype=float, device="cpu"))
    one.apply_actions(wp.array(actions, dtype=float, device="cpu"))
    three.simulate()
    for _ in range(3):
        one.simulate()
    assert three.state_0 is state and three.state_0.body_q.ptr == body_q
    assert np.abs(three.state_0.joint_q.numpy() - start).max() > 1e-4  # the arms did move
    np.testing.assert_allclose(three.state_0.joint_q.numpy(), one.state_0.joint_q.numpy(), atol=1e-6)
