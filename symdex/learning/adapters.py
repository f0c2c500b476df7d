"""Env adapters: SYMDEX's baselines as other streams of the one runner.

The runner trains one ``SubtaskPPO`` per entry of ``env.subtasks`` (a *stream*), writes stream k's
action into agent ``subtask_agent[n, k]`` and gives it ``rewards[:, k]``. An adapter wraps a task
env and presents other streams, as Isaac Lab's ``multi_agent_to_single_agent`` presents a
multi-agent env as one agent; the registry ``symdex.algorithms.ALGOS`` pairs each with networks.

- ``SubtaskStreams``: the task's subtasks as they are (SYMDEX, symdex-mlp, SM-aug).
- ``CentralCritic`` (SM-c): the subtasks' own policy observations, but every stream's critic sees
  all subtasks' critic observations and gets the total reward, and the runner gives them one critic.
- ``GlobalStream`` (E-PPO): one stream, the subtasks' observations concatenated, all arms' joints
  as its action, the total reward.
- ``ArmStreams`` (IPPO): one stream per arm, observing whatever subtask its arm holds.
- ``SharedArmStream`` (E-IPPO): one stream whose rows are the arms of all worlds (2N rows for N
  worlds): one policy trained on both arms' data.
- ``StudentStream`` (distillation): one stream "student", E-PPO's cut of the worlds seen through
  the task's global view (no privileged terms), carrying what the subtask teachers act on.

Why the representations are right: under a group element g a world's subtasks keep their order and
their observations (o_k(g.s) = rho_k(g) o_k(s), the task env's contract); only the arm holding each
subtask changes. So a vector of subtask blocks in subtask order transforms block by block (the
permutation g induces on subtask slots is the identity), while a vector in arm order (the joint
action) transforms by the scene's joint representation, which swaps the arm blocks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import TensorDict
from torch import nn

from symdex.groups import direct_sum, trivial
from symdex.learning.runner import scatter_subtask_actions
from symdex.learning.vec_env import SubtaskSpec, SymmetricVecEnv

# The task env's per-world extras, which every row of a world repeats.
REPEATED_EXTRAS = ("time_outs", "success", "element", "capacity_overflow")


class SubtaskStreams:
    """The task env's subtasks as the streams, unchanged; the base of the other adapters, which
    override ``subtasks``, ``subtask_agent`` and the three maps ``observe``, ``stream_rewards`` and
    ``task_actions``. Each map is given ``held``, the task env's ``subtask_agent`` for the
    observation the actions were chosen on (a step's resets change it before it returns)."""

    shared_critic = False

    def __init__(self, env: SymmetricVecEnv) -> None:
        self.env = env
        self.subtasks: tuple[SubtaskSpec, ...] = env.subtasks
        self.num_envs = self.num_worlds = env.num_envs
        self.num_agents = env.num_agents
        self.agent_action_dim = env.agent_action_dim
        self.num_actions = env.num_actions
        self.max_episode_length = env.max_episode_length
        self.device = env.device
        self.group = env.group
        # Only what the env offers, so that the runner's StatefulEnv and ConfiguredEnv checks answer for it.
        for name in ("config", "resumable_settings", "state_dict", "load_state_dict"):
            if hasattr(env, name):
                setattr(self, name, getattr(env, name))

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.env.episode_length_buf

    @property
    def subtask_agent(self) -> torch.Tensor:
        return self.env.subtask_agent

    @property
    def curriculum_stage(self) -> int:
        return self.env.curriculum_stage

    def set_curriculum_stage(self, stage: int) -> None:
        self.env.set_curriculum_stage(stage)

    def observe(self, obs: TensorDict, held: torch.Tensor) -> TensorDict:
        return obs

    def stream_rewards(self, rewards: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        return rewards

    def task_actions(self, actions: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        return actions

    def get_observations(self) -> TensorDict:
        return self.observe(self.env.get_observations(), self.env.subtask_agent)

    def reset(self) -> TensorDict:
        obs = self.env.reset()
        return self.observe(obs, self.env.subtask_agent)

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict[str, Any]]:
        held = self.env.subtask_agent.clone()
        obs, rewards, dones, extras = self.env.step(self.task_actions(actions, held))
        rows = self.num_envs // self.num_worlds  # every row of a world ends its episode with it
        extras = {**extras, **{key: extras[key].repeat(rows) for key in REPEATED_EXTRAS if key in extras},
                  "task_reward": rewards.sum(dim=1)}
        if extras.get("final_observations") is not None:  # the state before the reset: the old assignment
            extras["final_observations"] = self.observe(extras["final_observations"], held)
        return self.observe(obs, self.env.subtask_agent), self.stream_rewards(rewards, held), dones.repeat(rows), extras

    def policy(self, actors: Mapping[str, nn.Module]) -> Callable[[TensorDict], torch.Tensor]:
        """The task env's joint action from its own observations, by the streams' actors (name ->
        network, mean actions): a trained policy played on the env itself (the dashboard)."""
        def act(obs: TensorDict) -> torch.Tensor:
            with torch.inference_mode():
                held = self.env.subtask_agent
                streams = self.observe(obs, held)
                means = [actors[s.name](streams[s.name]["policy"]) for s in self.subtasks]
                return self.task_actions(scatter_subtask_actions(means, self.subtask_agent, self.num_agents), held)

        return act


def _stream(policy: torch.Tensor, critic: torch.Tensor) -> TensorDict:
    return TensorDict({"policy": policy, "critic": critic}, batch_size=[policy.shape[0]])


class CentralCritic(SubtaskStreams):
    """SM-c: each subtask's stream keeps its policy observation and action; its critic observation
    is every subtask's critic observation in subtask order (invariant critic on the direct sum of
    their representations) and its reward the total, so one critic (``shared_critic``) serves all."""

    shared_critic = True

    def __init__(self, env: SymmetricVecEnv) -> None:
        super().__init__(env)
        critic_rep = direct_sum([s.critic_obs_rep for s in env.subtasks], name="subtask critics")
        self.subtasks = tuple(dataclasses.replace(s, critic_obs_dim=critic_rep.dim, critic_obs_rep=critic_rep)
                              for s in env.subtasks)

    def observe(self, obs: TensorDict, held: torch.Tensor) -> TensorDict:
        critic = torch.cat([obs[s.name]["critic"] for s in self.subtasks], dim=1)
        return TensorDict({s.name: _stream(obs[s.name]["policy"], critic) for s in self.subtasks},
                          batch_size=[self.num_envs])

    def stream_rewards(self, rewards: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        return rewards.sum(dim=1, keepdim=True).repeat(1, len(self.subtasks))


class GlobalStream(SubtaskStreams):
    """E-PPO: one stream "global". Observation: the subtasks' policy observations concatenated in
    subtask order, on which g acts as the direct sum of their representations; action: all arms'
    joints in arm order, on which g acts by the scene's joint representation ``env.symmetry.joints``
    (derived from the model: it swaps the arm blocks and applies the joint signs). A policy
    equivariant between the two maps the global observation of g.s to the mirrored joint action.
    Critic: the concatenated critic observations (invariant); reward: the total."""

    def __init__(self, env: SymmetricVecEnv) -> None:
        super().__init__(env)
        obs_rep = direct_sum([s.obs_rep for s in env.subtasks], name="subtask observations")
        critic_rep = direct_sum([s.critic_obs_rep for s in env.subtasks], name="subtask critics")
        joints = env.symmetry.joints
        self.num_agents, self.agent_action_dim = 1, env.num_actions
        self.subtasks = (SubtaskSpec("global", obs_rep.dim, critic_rep.dim, env.num_actions, obs_rep, critic_rep,
                                     joints),)
        self._agents = torch.zeros(env.num_envs, 1, dtype=torch.long, device=env.device)

    @property
    def subtask_agent(self) -> torch.Tensor:
        return self._agents

    def observe(self, obs: TensorDict, held: torch.Tensor) -> TensorDict:
        return TensorDict({"global": _stream(*(torch.cat([obs[s.name][key] for s in self.env.subtasks], dim=1)
                                               for key in ("policy", "critic")))}, batch_size=[self.num_envs])

    def stream_rewards(self, rewards: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        return rewards.sum(dim=1, keepdim=True)


class _ArmView(SubtaskStreams):
    """What an arm observes: the observation of the subtask it holds in its world, followed by a
    one-hot code of that subtask (g acts trivially on the code: it changes which arm does a
    subtask, not which subtask a row does). Where the subtasks share one observation layout and
    representation (box-lift's two sides), every subtask's observation fills the same columns, and
    the code alone tells them apart, as one policy doing both subtasks needs. Where they differ
    (table-clean's 84 and 87), each subtask has its own block of columns, zeros in the others:
    zero-padding to the widest would give no linear group action, while disjoint blocks give the
    direct sum of the subtasks' representations. Rewards: each arm's subtask's."""

    def __init__(self, env: SymmetricVecEnv) -> None:
        super().__init__(env)
        if env.num_agents != len(env.subtasks):
            raise ValueError(f"{type(self).__name__} needs one subtask per arm: {len(env.subtasks)} subtasks for "
                             f"{env.num_agents} arms")
        code = trivial(env.group, len(env.subtasks))
        self._columns: dict[str, list[int]] = {}
        reps = {}
        for key, rep_name in (("policy", "obs_rep"), ("critic", "critic_obs_rep")):
            own = [getattr(s, rep_name) for s in env.subtasks]
            shared = len({rep.images for rep in own}) == 1
            widths = [0 if shared else rep.dim for rep in own]
            self._columns[key] = [sum(widths[:k]) for k in range(len(own))] + [own[0].dim if shared else sum(widths)]
            reps[key] = direct_sum((own[:1] if shared else own) + [code],
                                   name=f"{'shared' if shared else 'per-subtask'} {key} columns + subtask code")
        self.arm_obs_rep, self.arm_critic_rep = reps["policy"], reps["critic"]

    def _arm_rows(self, obs: TensorDict, held: torch.Tensor, key: str) -> torch.Tensor:
        """(arms, worlds, width): row [a, w] is what arm a of world w observes."""
        specs, n = self.env.subtasks, self.env.num_envs
        *starts, code = self._columns[key]
        rows = torch.zeros(self.env.num_agents, n, code + len(specs), device=self.device)
        worlds = torch.arange(n, device=self.device)
        for k, (spec, start) in enumerate(zip(specs, starts)):
            x = obs[spec.name][key]
            rows[held[:, k], worlds, start:start + x.shape[1]] = x
            rows[held[:, k], worlds, code + k] = 1.0
        return rows

    def _arm_rewards(self, rewards: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        """(worlds, arms): the reward of the subtask each arm held."""
        return torch.zeros_like(rewards).scatter_(1, held, rewards)


class ArmStreams(_ArmView):
    """IPPO: stream "arm_a" is arm a in every world, plain networks, no swapping of assignments by
    the policy: in a mirrored world each arm does the other subtask, told by the code. An arm is not
    mapped to itself by g, so its stream carries no group action (trivial representations, which
    only symmetry-aware networks would read)."""

    def __init__(self, env: SymmetricVecEnv) -> None:
        super().__init__(env)
        g, d = env.group, env.agent_action_dim
        w, wc = self.arm_obs_rep.dim, self.arm_critic_rep.dim
        self.subtasks = tuple(SubtaskSpec(f"arm_{a}", w, wc, d, trivial(g, w), trivial(g, wc), trivial(g, d))
                              for a in range(env.num_agents))
        self._agents = torch.arange(env.num_agents, device=env.device).repeat(env.num_envs, 1)

    @property
    def subtask_agent(self) -> torch.Tensor:
        return self._agents

    def observe(self, obs: TensorDict, held: torch.Tensor) -> TensorDict:
        policy, critic = (self._arm_rows(obs, held, key) for key in ("policy", "critic"))
        return TensorDict({s.name: _stream(policy[a], critic[a]) for a, s in enumerate(self.subtasks)},
                          batch_size=[self.num_envs])

    def stream_rewards(self, rewards: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        return self._arm_rewards(rewards, held)


class SharedArmStream(_ArmView):
    """E-IPPO: one stream "arms" whose row a N + w is arm a of world w (``num_envs`` = arms x worlds,
    ``num_worlds`` = N: the first N rows count the episodes), so one policy and one critic train on
    both arms' data. g maps the row of the arm doing subtask k in s to the row of the arm doing it in
    g.s, by ``arm_obs_rep``; the action is the arm's joints (the subtasks' common representation)."""

    def __init__(self, env: SymmetricVecEnv) -> None:
        super().__init__(env)
        if len({s.action_rep.images for s in env.subtasks}) != 1:
            raise ValueError("SharedArmStream needs every subtask's action representation to be the same")
        self.num_envs = env.num_agents * env.num_envs
        self.num_agents = 1
        self.num_actions = env.agent_action_dim
        self.subtasks = (SubtaskSpec("arms", self.arm_obs_rep.dim, self.arm_critic_rep.dim, env.agent_action_dim,
                                     self.arm_obs_rep, self.arm_critic_rep, env.subtasks[0].action_rep),)
        self._agents = torch.zeros(self.num_envs, 1, dtype=torch.long, device=env.device)

    @property
    def subtask_agent(self) -> torch.Tensor:
        return self._agents

    def observe(self, obs: TensorDict, held: torch.Tensor) -> TensorDict:
        policy, critic = (self._arm_rows(obs, held, key).flatten(0, 1) for key in ("policy", "critic"))
        return TensorDict({"arms": _stream(policy, critic)}, batch_size=[self.num_envs])

    def stream_rewards(self, rewards: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        return self._arm_rewards(rewards, held).T.reshape(-1, 1)

    def task_actions(self, actions: torch.Tensor, held: torch.Tensor) -> torch.Tensor:
        return actions.view(self.env.num_agents, self.env.num_envs, -1).transpose(0, 1).reshape(self.env.num_envs, -1)


STUDENT_STREAM = "student"


class StudentStream(GlobalStream):
    """Distillation: E-PPO's one stream, named "student", whose policy observation is ``view``'s
    global observation (``symdex.tasks.global_view``: every arm's block in arm order, then the
    scene's terms, nothing privileged). Its observation also carries what the subtask teachers act
    on, the task env's own observations ("teacher") and which arm holds each subtask
    ("subtask_agent"): a teacher labels every state the student sees."""

    def __init__(self, env: SymmetricVecEnv, view) -> None:
        super().__init__(env)
        self.view = view
        (stream,) = self.subtasks
        self.subtasks = (dataclasses.replace(stream, name=STUDENT_STREAM, obs_dim=view.dim, obs_rep=view.obs_rep,
                                             action_rep=view.action_rep),)

    def observe(self, obs: TensorDict, held: torch.Tensor) -> TensorDict:
        critic = torch.cat([obs[s.name]["critic"] for s in self.env.subtasks], dim=1)
        student = TensorDict({"policy": self.view(obs, held), "critic": critic, "teacher": obs, "subtask_agent": held},
                             batch_size=[self.num_envs])
        return TensorDict({STUDENT_STREAM: student}, batch_size=[self.num_envs])
