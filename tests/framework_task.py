"""A small task on the bare tabletop, built only from the framework, for its tests: two subtasks
with different observation layouts (the second also sees a goal point, 3 more columns), a reward
table of two shared terms, no objects. Not registered: tests add it beside the real tasks."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from symdex.kernels.geometry import body_position, write_vec3
from symdex.kernels.state import SimView
from symdex.kernels.terms import EpisodeEnd, end_step, hand_joint_power, write_arm_actions, write_arm_block
from symdex.tasks.base import EnvConfig, TaskEnv
from symdex.tasks.observations import ABSENT, ARM_TERMS, LAST_ACTION, ObsLayout, ObsTerm, column_struct
from symdex.tasks.rewards import Penalty, RewardTable, RewardTerm

REWARDS = RewardTable(RewardTerm("palm_to_goal", 0.5), RewardTerm("energy", Penalty(-1e-6, -1e-3)))
PALM_TO_GOAL, ENERGY = REWARDS.columns("palm_to_goal", "energy")
TermValues = REWARDS.vector
GOAL = (0.1, -0.2, 0.3)  # the right arm's; the left arm's is its mirror image
PLAIN = ObsLayout(ARM_TERMS + (LAST_ACTION,))
WITH_GOAL = ObsLayout(ARM_TERMS + (ObsTerm("goal", "position"), LAST_ACTION))
PalmGoalColumns = column_struct("PalmGoalColumns", __name__, PLAIN, WITH_GOAL)

PalmGoalRewards = REWARDS.config_class("PalmGoalRewards", "the test task's weights")


@dataclass
class PalmGoalConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    rewards: PalmGoalRewards = field(default_factory=PalmGoalRewards)


@wp.kernel
def _observe(view: SimView, palm_body: wp.array(dtype=int), goals: wp.array(dtype=wp.vec3),
             subtask_agent: wp.array2d(dtype=int), last_actions: wp.array2d(dtype=float),
             columns: wp.array(dtype=PalmGoalColumns), obs: wp.array2d(dtype=float), critic: wp.array2d(dtype=float)):
    w, k = wp.tid()
    row = k * subtask_agent.shape[0] + w
    agent = subtask_agent[w, k]
    cols = columns[k]
    write_arm_block(view, obs, row, cols.palm_position, cols.palm_rotation, cols.joint_position, cols.joint_velocity,
                    w, agent, palm_body[agent], 0.0, wp.rand_init(0))
    if cols.goal != ABSENT:
        write_vec3(obs, row, cols.goal, goals[agent])
    write_arm_actions(last_actions, obs, row, cols.last_action, w, agent, view.agent_dofs)
    for i in range(cols.policy_end):
        critic[row, i] = obs[row, i]


@wp.kernel
def _evaluate(view: SimView, palm_body: wp.array(dtype=int), goals: wp.array(dtype=wp.vec3), subtask_agent: wp.array2d(dtype=int),
              episode: EpisodeEnd, weights: wp.array2d(dtype=float), terms: wp.array3d(dtype=float),
              rewards: wp.array2d(dtype=float)):
    w, k = wp.tid()
    agent = subtask_agent[w, k]
    if k == 0:  # no success and nothing to drop: the episode runs to its time-out
        end_step(episode, w, False, False)
    palm = body_position(view.body_q, w * view.bodies_per_world + palm_body[agent])
    values = TermValues()
    values[PALM_TO_GOAL] = -wp.length(palm - goals[agent])
    values[ENERGY] = hand_joint_power(view, w, agent)
    total = float(0.0)
    for t in range(2):
        terms[w, k, t] = weights[k, t] * values[t]
        total = total + terms[w, k, t]
    rewards[w, k] = total


class PalmGoalEnv(TaskEnv):
    """Subtask "plain" sees its arm; subtask "with_goal" also sees where its palm should go."""

    scene = "tabletop"
    subtask_names = ("plain", "with_goal")
    obs_layout = PLAIN
    critic_layout = PLAIN
    subtask_layouts = {"with_goal": (WITH_GOAL, WITH_GOAL)}
    obs_columns = PalmGoalColumns
    reward_table = REWARDS

    def __init__(self, config: PalmGoalConfig) -> None:
        self.task = config
        super().__init__(config.env)

    @property
    def config(self) -> PalmGoalConfig:
        return self.task

    def _task_setup(self) -> None:
        base_y = [float(self.sim.body_poses()[0, r.link_bodies[0], 1]) for r in self.sim.robots]
        goals = [np.asarray(GOAL) * (1.0 if y < 0 else np.array([1.0, -1.0, 1.0])) for y in base_y]
        self.goals = wp.array(np.asarray(goals, np.float32), dtype=wp.vec3, device=self.wp_device)
        self.palm_body = wp.array([r.palm_body for r in self.sim.robots], dtype=int, device=self.wp_device)
        self.view = self.sim.view()

    def _task_observations(self, obs: wp.array, critic: wp.array) -> None:
        wp.launch(_observe, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.view, self.palm_body, self.goals, self.subtask_agent_wp, self.last_actions,
                          self.columns],
                  outputs=[obs, critic])

    def _task_evaluate(self) -> None:
        wp.launch(_evaluate, dim=(self.num_envs, self.num_subtasks), device=self.wp_device,
                  inputs=[self.view, self.palm_body, self.goals, self.subtask_agent_wp,
                          self.episode_end(1, 0.0), self.weights],
                  outputs=[self.terms, self.rewards])
