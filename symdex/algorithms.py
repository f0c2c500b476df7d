"""The training algorithms of ``--algo``: SYMDEX and the paper's baselines (tasks.md section 7, the
paper's Sec. 5 and Table 3), each an env adapter (``symdex.learning.adapters``), networks, the
learners that train its streams (PPO for all of these) and PPO overrides, on the one runner. All
share the config's PPO settings otherwise. docs/adding_an_algorithm.md adds a row.

| | E-PPO | IPPO | E-IPPO | SM-c | SM-aug | SYMDEX |
|---|---|---|---|---|---|---|
| policies | 1 | 2 | 1 | 2 | 2 | 2 |
| tasks per policy | 2 | 2 | 2 | 1 | 1 | 1 |
| action dim per policy | 44 | 22 | 22 | 22 | 22 | 22 |
| value functions | 1 | 2 | 1 | 1 | 2 | 2 |
| equivariant network | yes | no | yes | yes | no | yes |

Kept light (no torch): the train CLI reads the names before it imports anything heavy, so a row
names its adapter and learners rather than holding them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal


@dataclass(frozen=True)
class Algorithm:
    summary: str
    adapter: str  # a class of symdex.learning.adapters, applied to the task env
    networks: Literal["equivariant", "mlp"]  # equivariant actors and invariant critics, or plain MLPs
    ppo: dict[str, Any] = field(default_factory=dict)  # PPOConfig fields set for every stream
    # "module:function": given the networks (a symdex.learning.models.ModelFactory), the function
    # returns the runner's learner factory (symdex.learning.runner.LearnerFactory).
    learners: str = "symdex.learning.ppo:ppo_learners"


ALGOS: dict[str, Algorithm] = {
    "symdex": Algorithm("SYMDEX: an equivariant actor and an invariant critic per subtask, each subtask's actor "
                        "acting through the arm that holds it (the paper's method)", "SubtaskStreams", "equivariant"),
    "symdex-mlp": Algorithm("SYMDEX's structure with plain MLPs", "SubtaskStreams", "mlp"),
    "symdex-aug": Algorithm("SM-aug: plain MLPs per subtask trained on every sample and its mirror image",
                            "SubtaskStreams", "mlp", {"symmetry_augmentation": True}),
    "e-ppo": Algorithm("E-PPO: one equivariant policy over both arms' joints from all subtasks' observations, one "
                       "invariant critic on the total reward", "GlobalStream", "equivariant"),
    "ippo": Algorithm("IPPO: a plain-MLP policy and critic fixed to each arm, doing whichever subtask the arm holds "
                      "(told by a one-hot task code)", "ArmStreams", "mlp"),
    "e-ippo": Algorithm("E-IPPO: one equivariant 22-D policy and one critic shared by both arms (twice the data), "
                        "with a one-hot task code", "SharedArmStream", "equivariant"),
    "sm-c": Algorithm("SM-c: SYMDEX's equivariant per-subtask policies with one centralised invariant critic on the "
                      "total reward", "CentralCritic", "equivariant"),
}
