"""Finishing a task must pay more than holding just short of it.

A task whose episode ends on success pays its one-off bonus and then nothing; a world that holds
the nearly-finished state instead (the box tilted past the goal's tolerance, the pin short of the
hole) keeps being paid the hold's dense terms, and PPO bootstraps its time-out with V(final
observation), which for a critic without the elapsed time is holding on forever: rate / (1 - gamma).
Where that is near the bonus, the optimum is never to finish (docs/results.md: box-lift's success
fell from 0.81 to 0.45 at curriculum stage 6 with the bonus at 2000; at 5000 it rose to 0.99).
The scripted solutions measure the rate where it matters: over the hold success needs.
"""

import numpy as np

from symdex.learning.ppo import PPOConfig

GAMMA = PPOConfig().gamma
MARGIN = 2.0  # the bonus against holding forever at the scripted hold's rate


def hold_rates(env, paid: np.ndarray) -> np.ndarray:
    """Per subtask, the dense reward a step (every term but the bonus, weighted) over the last
    ``hold_steps`` steps of ``paid`` (steps, subtasks, terms): one world's terms up to its success."""
    dense = np.delete(paid, env.term_names.index("success"), axis=2).sum(axis=2)
    return dense[-env.task.hold_steps:].mean(axis=0)


def assert_finishing_outweighs_holding(env, paid: np.ndarray) -> None:
    """The bonus is at least MARGIN times what each subtask would earn holding its scripted hold
    forever (for the tasks whose episodes end on success: table-clean and bowl-stir go on)."""
    bonus = env.weights.numpy()[:, env.term_names.index("success")]
    forever = hold_rates(env, np.asarray(paid)) / (1.0 - GAMMA)
    short = {name: (float(b), round(float(f))) for name, b, f in zip(env.subtask_names, bonus, forever)
             if b < MARGIN * f}
    assert not short, f"success bonus against holding forever at gamma {GAMMA}: {short}"
