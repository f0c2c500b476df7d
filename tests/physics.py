"""The fast physics the GPU configs train on (configs/box_lift.toml's solver settings: the box-box
primitive, capped GJK and solver iterations), read from the configs, so that a scripted solution
can prove its task solvable on the physics a teacher trains on as well as on the default."""

from dataclasses import replace

from symdex.config import from_dict, read_toml
from symdex.sim.simulation import SimConfig


def trained_sim(config: str) -> SimConfig:
    """The simulation settings of ``configs/<config>.toml`` (the task default where it sets none)."""
    _, tables = read_toml(config)
    sim = tables.get("task_config", {}).get("env", {}).get("sim", {})
    return from_dict(SimConfig, sim, f"configs/{config}.toml: task_config.env.sim")


# Box-lift's solver settings at the task default's 1/120 s x 6, which threading and bowl-stir train
# on; box-lift itself trains at 1/80 s x 4 (its test reads its own config, trained_sim).
FAST_SIM = replace(trained_sim("box_lift"), physics_dt=SimConfig().physics_dt, decimation=SimConfig().decimation)
# The scripted tests' "physics" parameter: the task's own and the fast one (box-lift's solver
# settings; a task that trains on them itself reads its own config, task_physics).
PHYSICS = {"default": SimConfig(), "fast": FAST_SIM}


def task_physics(config: str) -> dict[str, SimConfig]:
    """The "physics" parameter of a task whose config trains on fast physics of its own: the task
    default and ``configs/<config>.toml``'s."""
    return {"default": SimConfig(), "fast": trained_sim(config)}


def one_world(sim: SimConfig) -> SimConfig:
    """``sim`` for a test's one world with the contact room it has among the GPU's 4096: MuJoCo-Warp
    pools nconmax x worlds contacts over all worlds, so a world may hold more than nconmax (on the
    box-box primitive a palm squeeze or a grasp reaches 105-120), where one world alone would
    overflow and drop contacts that training keeps. The constraint rows (njmax) are per world there
    too, and stay as configured."""
    return replace(sim, solver=replace(sim.solver, nconmax=4 * sim.solver.nconmax))
