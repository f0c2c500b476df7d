"""Success-gated curriculum: every ``update_freq`` iterations, advance a stage if training succeeds.

The paper (Appendix, curriculum) checks every 100 policy updates whether the training success rate
(the release: the last 1000 finished episodes) exceeds 0.7 and then moves to the next of 10 stages
(stage 0 to ``MAX_STAGE``, the stages the env's randomisation and reward schedules span).
Two choices beyond that: a check needs a full window (a handful of lucky early episodes must not
advance the stage), and the window is emptied on advancing, so the next decision is measured on
the new stage only rather than on episodes of the easier one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Protocol

import torch

from symdex.config import Checked, PositiveInt, below
from symdex.kernels.randomization import MAX_STAGE


@dataclass(frozen=True)
class CurriculumConfig(Checked):
    enabled: bool = True
    update_freq: PositiveInt = 100
    # A success rate above it advances; one of 1 or more could never be (enabled = false says so).
    threshold: Annotated[float, below(1)] = 0.7
    window: PositiveInt = 1000


class CurriculumEnv(Protocol):
    def set_curriculum_stage(self, stage: int) -> None: ...


class CurriculumManager:
    """Tracks finished episodes' success and advances ``stage`` (from ``stage``, the env's at the
    start, up to ``MAX_STAGE``) on the environment."""

    def __init__(self, cfg: CurriculumConfig, stage: int = 0) -> None:
        self.cfg = cfg
        self.stage = stage
        self._successes = torch.zeros(0)

    def record(self, successes: torch.Tensor) -> None:
        """Append the outcomes (bool, in finishing order) of newly finished episodes."""
        joined = torch.cat([self._successes, successes.detach().float().cpu().flatten()])
        self._successes = joined[-self.cfg.window :]

    @property
    def num_episodes(self) -> int:
        return int(self._successes.numel())

    @property
    def success_rate(self) -> float:
        """Mean success over the window; NaN while no episode has finished."""
        return float(self._successes.mean()) if self.num_episodes else float("nan")

    def on_iteration_end(self, iteration: int, env: CurriculumEnv) -> bool:
        """Call after ``iteration`` iterations have completed (1-based); returns whether the stage advanced."""
        cfg = self.cfg
        if (
            not cfg.enabled
            or iteration % cfg.update_freq != 0
            or self.stage >= MAX_STAGE
            or self.num_episodes < cfg.window
            or self.success_rate <= cfg.threshold
        ):
            return False
        self.stage += 1
        self._successes = torch.zeros(0)
        env.set_curriculum_stage(self.stage)
        return True

    def state_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "successes": self._successes.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        stage = int(state["stage"])
        if not 0 <= stage <= MAX_STAGE:
            raise ValueError(f"curriculum stage {stage} outside 0..{MAX_STAGE}")
        self.stage = stage
        self._successes = state["successes"].float().cpu()[-self.cfg.window :]
