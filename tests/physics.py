"""The fast physics the GPU configs train on (configs/box_lift.toml's [task_config.env.sim]: 1/60 s
substeps, the box-box primitive, capped solver iterations), read from that file, so that a scripted
solution can prove its task solvable on the physics a teacher trains on as well as on the default."""

from symdex.config import from_dict, read_toml
from symdex.sim.simulation import SimConfig

_, _tables = read_toml("box_lift")
FAST_SIM = from_dict(SimConfig, _tables["task_config"]["env"]["sim"], "configs/box_lift.toml: task_config.env.sim")
