"""Shared fixtures: small simulations built once per session on Warp's CPU device."""

import numpy as np
import pytest
import warp as wp

from symdex.groups import C2, C4, mirror_xz, quarter_turn_z
from symdex.sim.simulation import SimConfig, Simulation
from symdex.sim.symmetry import derive_symmetry

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING


@pytest.fixture(scope="session")
def tabletop() -> Simulation:
    return Simulation(SimConfig(scene="tabletop", num_worlds=2, device="cpu"))


@pytest.fixture(scope="session")
def tabletop_symmetry(tabletop):
    return derive_symmetry(tabletop, C2, mirror_xz())


@pytest.fixture(scope="session")
def four_arm() -> Simulation:
    return Simulation(SimConfig(scene="four_arm_table", num_worlds=4, device="cpu"))


@pytest.fixture(scope="session")
def four_arm_symmetry(four_arm):
    return derive_symmetry(four_arm, C4, quarter_turn_z())


def random_joint_vectors(sim: Simulation, count: int, seed: int, margin: float = 0.0) -> np.ndarray:
    """Uniform joint vectors inside the limits (continuous joints sampled in [-pi, pi])."""
    lower, upper = sim.joint_limits()
    lower, upper = np.maximum(lower, -np.pi) + margin, np.minimum(upper, np.pi) - margin
    return np.random.default_rng(seed).uniform(lower, upper, size=(count, sim.robot_dofs))
