"""Shared fixtures: small simulations built once per session on Warp's CPU device."""

import numpy as np
import pytest
import torch
import warp as wp

from symdex.groups import C2, C4, mirror_xz, quarter_turn_z
from symdex.sim.simulation import SimConfig, Simulation
from symdex.sim.symmetry import derive_symmetry

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One intra-op thread in every test: the tests' networks and batches are tiny (threads only add
    overhead: a box-lift iteration of two worlds takes 4 s instead of 0.6 on a busy 2-core
    machine), results are reproducible run to run, and a single process's initialisation and
    reductions round as each rank's of a distributed run do. Per test, as a CLI test may set its
    config's thread count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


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
