"""The world seen by one global policy: every arm's block in arm order, then the scene's terms.

Subtask policies see the world from the arm that holds their subtask, so which arm does what is
given to them. A global policy (a distilled student, E-PPO) acts for all arms at once and must
infer the assignment from the scene, so its observation lists the arms by index, not by role:
arm ``a``'s block is the per-arm terms of the observation of the subtask arm ``a`` holds, and the
scene's terms (object poses) follow once. Only policy-layout terms are read, so nothing privileged
(the critic's extra terms) reaches it.

The group acts on that vector as on the world: arm ``a``'s block moves to arm ``agent_perm[a]``,
transformed by the per-arm terms' kinds, and the scene's terms transform by theirs. On the action,
the same with the agent joint representation, which is the model's joint representation
(``SceneSymmetry.joints``): both derived from the model, as the subtask ones are.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from ..groups import Representation, block_permutation, direct_sum
from .observations import ARM_TERMS, LAST_ACTION, ObsLayout


@dataclass(frozen=True)
class StudentLayout:
    """Which policy-layout terms a global observation reads: ``arm`` from every arm's own subtask
    observation (each must be in every subtask's layout, of one kind), ``world`` once, from the first
    subtask whose layout has it (world-frame terms every subtask sees alike)."""

    arm: tuple[str, ...]
    world: tuple[str, ...]


# Every task's policy observation starts with the arm block and ends with the arm's last action.
ARM_BLOCK = tuple(t.name for t in ARM_TERMS) + (LAST_ACTION.name,)


def action_representation(agent_rep: Representation, agent_perm: Sequence[int]) -> Representation:
    """The joint action of all arms: arm ``a``'s block goes to arm ``agent_perm[a]``, transformed by
    ``agent_rep``."""
    return block_permutation(agent_rep.group, _inverse(agent_perm), agent_rep)


def _inverse(perm: Sequence[int]) -> list[int]:
    inverse = [0] * len(perm)
    for source, image in enumerate(perm):
        inverse[image] = source
    return inverse


class GlobalView:
    """Gathers the global observation from the subtask observations, with its representation.

    ``arm_columns[k]`` are the columns of subtask ``k``'s policy observation that form an arm block;
    ``world_sources`` the (subtask, column) of every scene entry. ``arm_rep`` and ``world_rep`` are
    how the group acts on one arm block and on the scene entries.
    """

    def __init__(self, subtasks: Sequence[str], arm_columns: Sequence[Sequence[int]], arm_rep: Representation,
                 world_sources: Sequence[tuple[int, int]], world_rep: Representation | None,
                 agent_perm: Sequence[int], action_rep: Representation, names: Sequence[str] = ()) -> None:
        if len(agent_perm) != len(subtasks):
            raise ValueError(f"a global view needs one subtask per arm: {len(subtasks)} subtasks, "
                             f"{len(agent_perm)} arms")
        if any(len(cols) != arm_rep.dim for cols in arm_columns):
            raise ValueError(f"every subtask's arm block must have the arm representation's {arm_rep.dim} columns")
        self.subtasks = tuple(subtasks)
        self.num_agents = len(agent_perm)
        self.names = tuple(names)
        self.arm_columns = torch.tensor([list(c) for c in arm_columns], dtype=torch.long)
        self.world_subtask = torch.tensor([k for k, _ in world_sources], dtype=torch.long)
        self.world_column = torch.tensor([c for _, c in world_sources], dtype=torch.long)
        reps = [block_permutation(arm_rep.group, _inverse(agent_perm), arm_rep)]
        if world_sources:
            reps.append(world_rep)
        self.obs_rep = direct_sum(reps, name="global_obs")
        if action_rep.group != arm_rep.group:
            raise ValueError(f"the action representation is of {action_rep.group}, "
                             f"the observation's of {arm_rep.group}")
        self.action_rep = action_rep
        self.dim = self.obs_rep.dim
        self.action_dim = self.action_rep.dim

    def __call__(self, obs: TensorDict, subtask_agent: torch.Tensor) -> torch.Tensor:
        """(N, dim) from a ``get_observations()`` TensorDict and ``subtask_agent`` (N, K)."""
        rows = [obs[name]["policy"] for name in self.subtasks]
        width = max(r.shape[1] for r in rows)
        stacked = torch.stack([torch.nn.functional.pad(r, (0, width - r.shape[1])) for r in rows], dim=1)
        n = stacked.shape[0]
        device = stacked.device
        holder = torch.empty_like(subtask_agent)  # holder[n, a]: the subtask arm a holds
        holder.scatter_(1, subtask_agent, torch.arange(len(self.subtasks), device=device).expand_as(subtask_agent))
        columns = self.arm_columns.to(device)[holder]  # (N, A, arm dim)
        arm_rows = stacked.gather(1, holder.unsqueeze(-1).expand(n, self.num_agents, width))
        arms = arm_rows.gather(2, columns).reshape(n, -1)
        world = stacked[:, self.world_subtask.to(device), self.world_column.to(device)]
        return torch.cat([arms, world], dim=1)


def global_view(env) -> GlobalView:
    """A task env's global view from its ``student_layout`` and policy layouts (see the module docstring)."""
    layout: StudentLayout | None = getattr(env, "student_layout", None)
    if layout is None:
        raise ValueError(f"task {type(env).__name__} declares no student_layout (which of its policy terms a "
                         "global policy reads per arm and which once): add one to its class")
    d = env.agent_action_dim
    policies = [env.layouts(spec.name)[0] for spec in env.subtasks]
    arm_columns, arm_terms = [], None
    for spec, policy in zip(env.subtasks, policies):
        by_name = {t.name: t for t in policy.terms}
        missing = [name for name in layout.arm if name not in by_name]
        if missing:
            raise ValueError(f"student_layout arm terms {missing} are not in subtask {spec.name!r}'s policy layout")
        terms = tuple(by_name[name] for name in layout.arm)
        if arm_terms is not None and terms != arm_terms:
            raise ValueError(f"student_layout arm terms differ in kind between subtasks ({spec.name!r})")
        arm_terms = terms
        offsets = policy.offsets(d)
        arm_columns.append([c for name in layout.arm for c in range(*offsets[name].indices(policy.dim(d)))])
    world_sources, world_terms = [], []
    for name in layout.world:
        owner = next((k for k, p in enumerate(policies) if name in p.offsets(d)), None)
        if owner is None:
            raise ValueError(f"student_layout world term {name!r} is in no subtask's policy layout")
        policy = policies[owner]
        world_terms.append(next(t for t in policy.terms if t.name == name))
        world_sources += [(owner, c) for c in range(*policy.offsets(d)[name].indices(policy.dim(d)))]
    r3, joints = env.symmetry.r3, env.agent_joint_rep
    arm_rep = ObsLayout(arm_terms).representation(r3, joints)
    world_rep = ObsLayout(tuple(world_terms)).representation(r3, joints) if world_terms else None
    names = [f"arm{a}/{n}" for a in range(env.num_agents) for n in layout.arm] + list(layout.world)
    return GlobalView([s.name for s in env.subtasks], arm_columns, arm_rep, world_sources, world_rep,
                      env.symmetry.agent_perm, env.symmetry.joints, names)
