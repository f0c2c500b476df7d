"""Task environments (``symdex.learning.vec_env``'s contract) as symmetric rollouts, and trained policies.

The vec_env contract resets worlds at random; a symmetric rollout needs world g to start from g.s0
for one sampled s0, and to stay g-related while it runs (per-world random pushes and observation
noise must be drawn once per orbit and transformed by g). ``OrbitEnv`` adds exactly that
(``reset_orbit``), plus the simulation and symmetry the mirror error is measured with.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from symdex.dashboard.follow import CheckpointFollower
from symdex.dashboard.frames import Frame, SourceInfo, world_labels
from symdex.dashboard.rollout import MirrorMeter, Policy, RandomActions, action_modes
from symdex.learning.runner import scatter_subtask_actions
from symdex.policy import load_actors, load_policy
from symdex.learning.vec_env import SymmetricVecEnv
from symdex.sim.simulation import Simulation
from symdex.sim.symmetry import SceneSymmetry


class NotAnOrbitEnv(TypeError):
    """The environment cannot start its worlds on one orbit, so it cannot be shown as a symmetric rollout."""


class OrbitEnv(SymmetricVecEnv, Protocol):
    """A task environment that can start its worlds on one group orbit."""

    sim: Simulation  # world n of the env is world n of the simulation
    symmetry: SceneSymmetry

    def reset_orbit(self, seed: int) -> TensorDict:
        """Sample one start s0 from ``seed``; world n starts from (n mod |G|).s0, its subtask assignment
        (``subtask_agent``) and mirrored flag following. Returns the observations, as ``reset`` does.
        Until the next reset, world n's random pushes and observation noise are g applied to those of
        world n - (n mod |G|), so that a g-equivariant policy keeps the worlds g-related."""
        ...

    # Optional: ``targets()``, the task's target points (symdex.tasks.base.TaskEnv.targets), drawn as markers.


def checkpoint_policy(path: str, env: SymmetricVecEnv, actors: Mapping[str, nn.Module]) -> Policy:
    """The deterministic joint policy of a policy file or runner checkpoint: its actor weights are
    loaded into ``actors`` (subtask name -> network, built as for training), each subtask's mean
    action is written into the arm that holds the subtask. Only the actors are read, so any number
    of worlds fits."""
    load_actors(load_policy(path), env.subtasks, actors)
    return subtask_actor_policy(env, actors)


def subtask_actor_policy(env: SymmetricVecEnv, actors: Mapping[str, nn.Module]) -> Policy:
    """Each subtask's actor (mean action) acting through the arm that holds the subtask."""
    def act(obs: TensorDict) -> torch.Tensor:
        with torch.inference_mode():
            means = [actors[s.name](obs[s.name]["policy"]) for s in env.subtasks]
            return scatter_subtask_actions(means, env.subtask_agent, env.num_agents)

    return act


def _plot_of(term: str, names: tuple[str, ...]) -> tuple[str, str]:
    """(chart, series label) of a logged term. A term whose key has a subtask's name as one of its
    ``/``-separated parts (``reward/side_a/progress``) is charted with the same term of the other
    subtasks (``reward/progress``, one series per subtask): terms differ in scale by orders of
    magnitude, so each has its own chart. Any other term is its own chart."""
    parts = term.split("/")
    owner = next((name for name in names if name in parts), None)
    if owner is None:
        return term, "all worlds"
    return "/".join(p for p in parts if p != owner), owner


class ScriptedActions:
    """Each world's scripted solution (``env.scripted_solution``), planned afresh for every episode
    (``plan``) from where that world starts, on a planner built once (a one-world simulation of the
    scene). A world the script cannot plan for (a start out of reach) holds still and says why."""

    def __init__(self, env: OrbitEnv, labels: tuple[str, ...]) -> None:
        from symdex.sim.simulation import SimConfig, Simulation

        self.env, self.labels = env, labels
        self.planner = Simulation(SimConfig(scene=env.sim.config.scene, num_worlds=1,
                                            solver=env.sim.config.solver))
        self.followers: list = []
        self.status = ""

    def plan(self) -> None:
        from symdex.tasks.scripting import PlanError

        self.followers, failed = [], []
        for world, label in enumerate(self.labels):
            try:
                self.followers.append(self.env.scripted_solution(world, self.planner))
            except PlanError as error:
                self.followers.append(None)
                failed.append(f"{label}: {error}")
        self.status = ("the scripted solution cannot be planned from this start (" + "; ".join(failed) +
                       "): that world holds still" if failed else "")

    def finished(self, world: int) -> None:
        """World ``world``'s episode ended: it holds still while the others play on."""
        self.followers[world] = None

    def __call__(self, obs) -> torch.Tensor:
        from symdex.tasks.scripting import PlanError

        actions = np.zeros((self.env.num_envs, self.env.num_actions))
        for world, follower in enumerate(self.followers):
            if follower is None:
                continue
            try:
                actions[world] = follower.action()
            except PlanError as error:  # a stop planned on arrival, from where things got to
                self.followers[world] = None
                self.status = f"{self.labels[world]}: the scripted solution lost its way ({error}): it holds still"
        return torch.as_tensor(actions, dtype=torch.float32)


class TaskRollout:
    """A task environment with one world per group element, restarted on an orbit after every episode.

    Episode e after ``reset(seed)`` starts from the orbit of ``seed + e``. When a world's episode
    ends (success, time out, termination) before the others', its outcome is recorded and its last
    pose held on show while the others play on to their own ends; then all restart together.
    Plots: each subtask's reward per world (series ``"<subtask>, <world>"``), one chart per logged
    term (a series per subtask where the term is a subtask's; charted while every world plays, as
    the env averages them over its worlds), and the successful episodes per world so far. A logged
    term that has been zero at every step since the reset (a health flag that never fired) is left
    out until it is not. ``policy_name`` (the checkpoint's path) is shown and recorded.

    With a ``follower``, ``policy`` acts through the actors the follower loads the newest checkpoint
    into; it looks for one between steps and swaps at episode boundaries (the curriculum stage
    follows the checkpoint's). Until the first has loaded, the policy mode plays mirrored random
    actions. An env with a ``scripted_solution`` (every registered task's) adds the "scripted" mode.
    """

    def __init__(self, env: OrbitEnv, policy: Policy | None = None, task: str = "task",
                 policy_name: str = "", follower: CheckpointFollower | None = None) -> None:
        missing = [name for name in ("reset_orbit", "sim", "symmetry") if not hasattr(env, name)]
        if missing:
            raise NotAnOrbitEnv(f"{type(env).__name__} lacks {missing}: a symmetric rollout needs an environment "
                                "that can start its worlds on one orbit (symdex.dashboard.task.OrbitEnv)")
        order = env.symmetry.group.order
        if env.num_envs != order:
            raise ValueError(f"a symmetric rollout under {env.symmetry.group} needs {order} worlds, "
                             f"the environment has {env.num_envs}")
        if follower is not None and policy is None:
            raise ValueError("following checkpoints needs the policy of the actors the follower loads into")
        self.env = env
        self.model = env.sim.model
        self.follower = follower
        self._labels = world_labels(order)
        self._modes = action_modes(env.symmetry.joints, policy)
        if follower is not None:
            self._modes["policy"] = lambda seed: self._followed(policy, RandomActions(env.symmetry.joints, seed))
        if hasattr(env, "scripted_solution"):
            self._modes["scripted"] = self._scripted
        self._script: ScriptedActions | None = None
        self._policy_name = policy_name
        self._targets = env.targets if hasattr(env, "targets") else None
        self.action_modes = tuple(self._modes)
        self._mode = self.action_modes[0]
        self._names = tuple(s.name for s in env.subtasks)
        self._meter = MirrorMeter(env.sim, env.symmetry)
        self.info = SourceInfo(
            scene=env.sim.config.scene, r3=env.symmetry.r3, dt=env.sim.config.policy_dt,
            title=f"**{task}** (subtasks {', '.join(self._names)}) under {env.symmetry.group}: "
                  f"{order} worlds, {', '.join(self._labels)}",
            subtasks=self._names, robot_bodies=tuple(tuple(r.link_bodies) for r in env.sim.robots),
            policy=policy_name, targets=self._targets().names if self._targets is not None else (), name=task)
        self._start(0, 0)

    def _followed(self, policy: Policy, meanwhile: Policy) -> Policy:
        # Decided per call: the follower swaps only between episodes, so an episode has one of them.
        return lambda obs: policy(obs) if self.follower.iteration is not None else meanwhile(obs)

    def _scripted(self, seed: int) -> ScriptedActions:
        if self._script is None:  # its planner takes seconds to build: once
            self._script = ScriptedActions(self.env, self._labels)
        return self._script

    @property
    def driver_status(self) -> str:
        """One line on what drives the worlds beyond the action mode: the checkpoint followed, or why
        the scripted solution holds a world still ("" where there is nothing to say)."""
        if self._mode == "scripted" and self._script is not None:
            return self._script.status
        return self.follower.status if self.follower is not None else ""

    def _playing(self) -> str:
        if self._mode != "policy":
            return ""
        if self.follower is None:
            return self._policy_name
        return self.follower.playing or "none yet: random, mirrored actions"

    @property
    def action_mode(self) -> str:
        return self._mode

    def set_action_mode(self, mode: str) -> None:
        if mode not in self._modes:
            raise ValueError(f"unknown action mode {mode!r}; choose from {self.action_modes}")
        self._mode = mode

    def _start(self, seed: int, episode: int) -> None:
        if self.follower is not None and self.follower.swap() and self.follower.stage != self.env.curriculum_stage:
            self.env.set_curriculum_stage(self.follower.stage)
        self._obs = self.env.reset_orbit(seed + episode)
        self._episode = episode
        self._outcomes: dict[int, str] = {}  # world -> how its episode ended, while others play on
        self._held: dict[int, tuple[np.ndarray, ...]] = {}  # world -> its (joints, poses, holders, targets) at the end
        if episode == 0:
            self._seed = seed
            self._step = 0
            self._policy = self._modes[self._mode](seed)
            self._successes = np.zeros(self.env.num_envs)
            self._fired: set[str] = set()
        if isinstance(self._policy, ScriptedActions):
            self._policy.plan()

    def reset(self, seed: int) -> Frame:
        if self.follower is not None:
            self.follower.poll()
        self._start(seed, 0)
        return self._frame({}, playing=self._playing())

    def _snapshot(self) -> tuple[np.ndarray, ...]:
        sim = self.env.sim
        targets = self._targets().points.astype(np.float32) if self._targets is not None else None
        return (sim.robot_q().copy(), sim.body_poses().copy(), self.env.subtask_agent.cpu().numpy(), targets)

    def step(self) -> Frame:
        if self.follower is not None:
            self.follower.poll()
        playing = self._playing()  # before an episode's end, where a newer checkpoint may take over
        before = self._snapshot()  # what a world that ends at this step is held at
        obs, rewards, dones, extras = self.env.step(self._policy(self._obs).to(self.env.device))
        self._obs = obs
        self._step += 1
        running = [n for n in range(self.env.num_envs) if n not in self._outcomes]
        ended = [n for n in running if bool(dones[n])]
        reward = rewards.cpu().numpy()
        curves: dict[str, dict[str, float]] = {"reward": {
            f"{name}, {label}": float(reward[n, k]) for k, name in enumerate(self._names)
            for n, label in enumerate(self._labels) if n in running}}
        if not self._outcomes:
            for term, value in extras["log"].items():
                value = float(value)
                if value != 0.0:
                    self._fired.add(term)
                if term in self._fired:
                    chart, label = _plot_of(term, self._names)
                    curves.setdefault(chart, {})[label] = value
        why = ""
        if ended:
            success, time_out = extras["success"].cpu().numpy(), extras["time_outs"].cpu().numpy()
            for n in ended:
                if isinstance(self._policy, ScriptedActions):
                    self._policy.finished(n)
                self._successes[n] += bool(success[n])
                outcome = "success" if success[n] else "time out" if time_out[n] else "terminated"
                self._outcomes[n] = f"{outcome} at step {self._step}"
                self._held[n] = tuple(None if part is None else part[n] for part in before)
            why = " · ".join(f"{label}: {self._outcomes.get(n, 'plays on')}" for n, label in enumerate(self._labels))
        curves["successful episodes"] = dict(zip(self._labels, map(float, self._successes)))
        over = len(self._outcomes) == self.env.num_envs
        frame = self._frame(curves, why, playing, finished=over)
        if over:
            # The env auto-reset the finished worlds at random; put all of them back on an orbit.
            self._start(self._seed, self._episode + 1)
        return frame

    def _assignment(self, agents: np.ndarray) -> str:
        robots = [r.name for r in self.env.sim.robots]
        rows = [f"| {label} | " + " | ".join(robots[a] for a in agents[n]) + " |"
                for n, label in enumerate(self._labels)]
        return "\n".join([f"| world | {' | '.join(self._names)} |", "|---" * (len(self._names) + 1) + "|", *rows])

    def _frame(self, curves: Mapping[str, Mapping[str, float]], ended: str = "", playing: str = "",
               finished: bool = False) -> Frame:
        """The frame on show, the worlds whose episode ended held where they were; ``finished``: this
        step ended the episode of the last world still playing."""
        q, body_q, holders, targets = self._snapshot()
        for n, (held_q, held_body_q, held_holders, held_targets) in self._held.items():
            q[n], body_q[n], holders[n] = held_q, held_body_q, held_holders
            if targets is not None:
                targets[n] = held_targets
        return Frame(step=self._step, episode=self._episode + finished, body_q=body_q, mirror=self._meter(q, body_q),
                     curves=curves, assignment=self._assignment(holders), holders=holders, ended=ended,
                     policy=playing, targets=targets)
