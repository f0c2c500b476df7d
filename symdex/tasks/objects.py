"""A task's free rigid objects with their curriculum randomisation, shared by every task.

``RandomizedObjects`` owns what the objects need across an episode: start poses drawn in the
untransformed frame and moved by each world's group element, a mass per object drawn when the
curriculum stage changes, one friction per world (objects and robots) drawn per episode, a random
push on every object every step, and the draws that a checkpoint restores.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import newton
import numpy as np
import warp as wp

from ..kernels.randomization import (
    MAX_STAGE,
    advance_counter,
    apply_object_params,
    random_object_force,
    randomize_friction,
    randomize_object_mass,
    reset_object_poses,
)
from ..sim.entities import ObjectSet

if TYPE_CHECKING:
    from .base import TaskEnv

Range = tuple[float, float]


class RandomizedObjects:
    """``poses``: per object (x, y, yaw ranges at the last stage, rest height of its centre[, its
    orientation before the yaw, x y z w]);
    ``masses``: per object; ``friction``: the world's; ``push``: the largest push (N) at the last stage.
    With ``poses_follow_curriculum`` off, poses are drawn from the full ranges at every stage."""

    def __init__(self, env: TaskEnv, paths: list[str], poses: list[tuple],
                 masses: list[Range], friction: Range, push: float, poses_follow_curriculum: bool = True) -> None:
        sim, dev = env.sim, env.wp_device
        self.env, self.friction, self.push = env, friction, push
        self.set = ObjectSet(sim, paths)
        if len(masses) != len(self.set):
            raise ValueError(f"{len(masses)} mass ranges for {len(self.set)} objects")
        self.pose_ranges = self.set.pose_ranges(poses)
        self.mass_ranges = wp.array(masses, dtype=wp.vec2, device=dev)
        self.friction_shapes = self.set.friction_shapes()
        self.pose_stage = env.stage if poses_follow_curriculum else wp.array([MAX_STAGE], dtype=int, device=dev)
        middle = float(np.mean(friction))
        # (worlds, objects + 1): each object's mass, then the world's friction; privileged observations.
        self.params = self.set.nominal_params(middle)
        self.initial_p = wp.zeros((env.num_envs, len(self.set)), dtype=wp.vec3, device=dev)
        mu = sim.model.shape_material_mu.numpy()
        mu[self.friction_shapes.numpy().ravel()] = middle
        sim.model.shape_material_mu.assign(mu)
        # Stage 0 writes no friction at resets: without this the solver kept the scene's own friction
        # (the hands' 1.0), and a restored checkpoint (which notifies) stepped differently.
        sim.solver.notify_model_changed(newton.ModelFlags.SHAPE_PROPERTIES)

    @property
    def objects(self):
        return self.set.objects

    def reset(self, mask: wp.array) -> None:
        env, sim = self.env, self.env.sim
        wp.launch(reset_object_poses, dim=env.num_envs, device=env.wp_device, inputs=[
            mask, env.seed, env.reset_counter, self.pose_stage, env.element, env.group_view, self.set.arrays,
            self.pose_ranges],
            outputs=[sim.state_0.joint_q, sim.state_0.joint_qd, self.initial_p])
        if env.curriculum_stage == 0:
            return  # stage 0 keeps friction at the middle of its range: nothing to write or notify
        wp.launch(randomize_friction, dim=env.num_envs, device=env.wp_device, inputs=[
            mask, env.seed, env.reset_counter, env.stage, wp.vec2(*self.friction), self.friction_shapes,
            sim.model.shape_material_mu, self.params, env.group_view.orbit])
        sim.solver.notify_model_changed(newton.ModelFlags.SHAPE_PROPERTIES)

    def stage_changed(self) -> None:
        """Draw every world's object masses for the new stage (see symdex.kernels.randomization)."""
        env, model = self.env, self.env.sim.model
        wp.launch(randomize_object_mass, dim=env.num_envs, device=env.wp_device, inputs=[
            env.seed, env.stage_counter, env.stage, self.set.arrays, self.mass_ranges, model.body_mass,
            model.body_inv_mass, model.body_inertia, model.body_inv_inertia, self.params, env.group_view.orbit])
        env.sim.solver.notify_model_changed(newton.ModelFlags.BODY_INERTIAL_PROPERTIES)
        wp.launch(advance_counter, dim=1, inputs=[env.stage_counter], device=env.wp_device)

    def pre_physics(self) -> None:
        env, s = self.env, self.env.sim
        wp.launch(random_object_force, dim=env.num_envs, device=env.wp_device, inputs=[
            env.seed, env.step_counter, env.stage, self.push, self.set.arrays, s.model.body_mass, env.element,
            env.group_view, s.state_0.body_f, s.state_1.body_f])

    def state_loaded(self) -> None:
        """After a checkpoint's draws are back: write them into the model again."""
        env, model = self.env, self.env.sim.model
        wp.launch(apply_object_params, dim=env.num_envs, device=env.wp_device, inputs=[
            self.params, self.set.arrays, self.friction_shapes, model.body_mass, model.body_inv_mass,
            model.body_inertia, model.body_inv_inertia, model.shape_material_mu])
        env.sim.solver.notify_model_changed(newton.ModelFlags.BODY_INERTIAL_PROPERTIES |
                                            newton.ModelFlags.SHAPE_PROPERTIES)
