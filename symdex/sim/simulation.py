"""Batched Newton simulation of a SYMDEX scene: N worlds, SolverMuJoCo, PD joint targets.

One scene USD is loaded once, replicated into ``num_worlds`` independent worlds (all at the
origin, so every world's frame is the env frame the kernels and the symmetry act in), and stepped
with mujoco_warp. The robots' joint state is exposed as zero-copy torch views, and resets write
only the selected worlds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import newton
import numpy as np
import warp as wp
from mujoco_warp import OverflowType
from newton.solvers import SolverMuJoCo

from ..config import Checked, NonNegativeFloat, PositiveFloat, PositiveInt, Range
from ..kernels.actions import articulation_mask_from_worlds, relative_joint_targets, reset_robot_joints
from ..kernels.state import SimView
from .assets import AssetError, RobotInfo, read_robots, scene_path


@dataclass
class SolverConfig(Checked):
    """MuJoCo solver settings. Capacities are per world: two hands on a box and the table need far
    more constraint rows than the 64 Newton would allot, and an overflow drops contacts (MuJoCo
    prints a warning; the env logs the share of worlds affected, see OVERFLOW_GROUPS).
    ``cone="elliptic"`` is needed for exact C4 symmetry: pyramidal friction cones are only
    mirror-, not quarter-turn-, symmetric."""

    iterations: PositiveInt = 20
    ls_iterations: PositiveInt = 10
    integrator: str = "implicitfast"
    cone: str = "pyramidal"
    solver: Literal["newton", "cg"] = "newton"
    tolerance: NonNegativeFloat = 1e-8  # MuJoCo's: the solver stops once the cost's relative improvement is below it
    ls_tolerance: NonNegativeFloat = 0.01
    # True: box-box pairs go through MuJoCo's general convex collider (GJK/EPA with polygon
    # clipping); False: through its box-box primitive (separating axes and face clipping).
    native_ccd: bool = True
    ccd_iterations: PositiveInt = 35  # MuJoCo's: GJK's iteration cap in the convex collider
    ccd_tolerance: NonNegativeFloat = 1e-6
    nconmax: PositiveInt | None = 100
    njmax: PositiveInt | None = 400


@dataclass
class ActionConfig(Checked):
    """The release's action processing: joint command += scale * clip(a); EMA onto the PD target."""

    arm_scale: NonNegativeFloat = 0.05
    hand_scale: NonNegativeFloat = 0.03
    joint_scales: dict[str, NonNegativeFloat] = field(default_factory=lambda: {"jth3": 0.015})
    ema_alpha: Annotated[float, Range(0, 1, low_open=True)] = 0.2  # 1: the target is the command; 0 would never move
    clip: PositiveFloat = 1.0


@dataclass
class SimConfig(Checked):
    scene: str = "tabletop"
    num_worlds: PositiveInt = 16
    device: str = "cpu"
    physics_dt: PositiveFloat = 1.0 / 120.0
    decimation: PositiveInt = 6
    contact_gap: NonNegativeFloat = 0.005  # Newton's default 0.1 m margin would create hundreds of idle contacts
    solver: SolverConfig = field(default_factory=SolverConfig)
    actions: ActionConfig = field(default_factory=ActionConfig)

    @property
    def policy_dt(self) -> float:
        return self.physics_dt * self.decimation


ARM_JOINTS = 6

# The solver's per-world overflow bits, grouped by what they cost; TaskEnv logs the share of worlds
# that hit each group in a step (sim/overflow/<group>). Capacity overflows drop constraint rows or
# contacts, so the physics is wrong: MuJoCo still prints those. The contact bits compare the count
# over all worlds with the shared buffer, so they flag every world at once (0 or 1, not a share);
# the two Newton bits only arise when Newton's collision pipeline feeds the solver, which ours does
# not. Iteration limits leave a substep less converged, which a squeezing grasp does now and then:
# counted, not printed (the line search's limit printed 2,385 times in 192 iterations of 4096 worlds).
# "other" keeps any further bit visible.
_CAPACITY_AND_LIMITS = {
    "constraints": int(OverflowType.NEFC | OverflowType.NJMAX_NNZ),
    "contacts": int(OverflowType.BROADPHASE | OverflowType.NARROWPHASE | OverflowType.CCD | OverflowType.EPA_HORIZON)
    | int(SolverMuJoCo.OverflowBits.CONTACT_PIPELINE | SolverMuJoCo.OverflowBits.SOLVER_NCONMAX),
    "iterations": int(OverflowType.ITERATIONS),
    "line_search": int(OverflowType.LS_ITERATIONS),
}
OVERFLOW_GROUPS = {**_CAPACITY_AND_LIMITS, "other": ~int(np.bitwise_or.reduce(list(_CAPACITY_AND_LIMITS.values())))}
UNPRINTED_OVERFLOWS = OVERFLOW_GROUPS["iterations"] | OVERFLOW_GROUPS["line_search"]
# The bits after which a world's physics is wrong (contacts or constraint rows were dropped).
CAPACITY_OVERFLOWS = OVERFLOW_GROUPS["contacts"] | OVERFLOW_GROUPS["constraints"]


@dataclass(frozen=True)
class RobotLayout:
    """One robot's place in every world's arrays (indices are within a world)."""

    info: RobotInfo
    name: str  # the robot's prim name in the scene, e.g. "right_robot"
    dof_offset: int  # first robot dof of this robot in the concatenated action/joint vector
    joint_names: tuple[str, ...]  # with the side prefix removed
    body_names: tuple[str, ...]
    palm_body: int  # body index within a world
    fingertip_bodies: tuple[int, ...]
    link_bodies: tuple[int, ...]  # every body of the robot, in Newton order


def build_model(scene: str | Path, num_worlds: int, device, contact_gap: float = 0.005
                ) -> tuple[newton.Model, newton.ModelBuilder]:
    """The scene replicated into ``num_worlds`` worlds at the origin, and the one-world builder."""
    world = newton.ModelBuilder()
    SolverMuJoCo.register_custom_attributes(world)  # before the import: the USD carries mjc:* attributes
    world.rigid_gap = contact_gap
    world.add_usd(str(scene_path(str(scene))), joint_ordering="dfs", enable_self_collisions=False)
    builder = newton.ModelBuilder()
    SolverMuJoCo.register_custom_attributes(builder)
    builder.replicate(world, num_worlds)
    return builder.finalize(device=device), world


class Simulation:
    """N replicated worlds of one scene, stepped at ``physics_dt`` with ``decimation`` substeps."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.device = wp.get_device(config.device)
        self.num_worlds = config.num_worlds
        path = scene_path(config.scene)
        self.scene_file: Path = path
        robots = read_robots(path)
        self.model, world = build_model(path, config.num_worlds, self.device, config.contact_gap)
        self.world_joint_labels = list(world.joint_label)
        self.world_body_labels = list(world.body_label)

        self.coords_per_world = world.joint_coord_count
        self.dofs_per_world = world.joint_dof_count
        self.bodies_per_world = world.body_count
        self.robots = self._layout_robots(world, robots)
        self.robot_dofs = sum(len(r.joint_names) for r in self.robots)
        self._robot_coords, self._robot_dofs = self._robot_indices(world)

        self.model.mujoco.flag_nativeccd.assign(np.array([config.solver.native_ccd]))
        self.solver = SolverMuJoCo(
            self.model,
            iterations=config.solver.iterations,
            ls_iterations=config.solver.ls_iterations,
            integrator=config.solver.integrator,
            cone=config.solver.cone,
            solver=config.solver.solver,
            tolerance=config.solver.tolerance,
            ls_tolerance=config.solver.ls_tolerance,
            ccd_iterations=config.solver.ccd_iterations,
            ccd_tolerance=config.solver.ccd_tolerance,
            nconmax=config.solver.nconmax,
            njmax=config.solver.njmax,
        )
        self.solver.mjw_model.opt.warn_overflow = int(OverflowType.ALL) & ~UNPRINTED_OVERFLOWS
        self.contact_sensors: list = []  # newton.sensors.SensorContact, updated after every policy step
        self.contacts = None
        # Contact sensors read forces after a policy step's last substep only: the earlier substeps
        # ask for the overflow bits alone and skip exporting every contact.
        self._substep_observables = self.solver.observables(kinds={SolverMuJoCo.ObservableKind.OVERFLOW})
        self.observables = self._substep_observables
        # The OR of the overflow bits of the last policy step's substeps, per world.
        self.step_overflow = wp.zeros(config.num_worlds, dtype=int, device=self.device)
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state_0)

        n, d = self.num_worlds, self.robot_dofs
        lower = self.model.joint_limit_lower.numpy()[self._robot_dofs[0]]
        upper = self.model.joint_limit_upper.numpy()[self._robot_dofs[0]]
        self.joint_lower = wp.array(lower, dtype=float, device=self.device)
        self.joint_upper = wp.array(upper, dtype=float, device=self.device)
        self.action_scale = wp.array(self._action_scales(), dtype=float, device=self.device)
        self.coord_index = wp.array(self._robot_coords, dtype=int, device=self.device)
        self.dof_index = wp.array(self._robot_dofs, dtype=int, device=self.device)
        self.command = wp.zeros((n, d), dtype=float, device=self.device)
        self.actions = wp.zeros((n, d), dtype=float, device=self.device)
        self.default_q = np.concatenate([np.asarray(r.info.default_q) for r in self.robots])
        self._reset_q = wp.zeros((n, d), dtype=float, device=self.device)
        self._reset_qd = wp.zeros((n, d), dtype=float, device=self.device)
        # One entry per world plus MuJoCo's global world -1 (always False), the shape solver.reset takes.
        self._reset_mask = wp.zeros(n + 1, dtype=bool, device=self.device)
        self._articulation_mask = wp.zeros(self.model.articulation_count, dtype=bool, device=self.device)
        self.reset(np.ones(n, dtype=bool), np.tile(self.default_q, (n, 1)), np.zeros((n, d)))

    # --- layout -------------------------------------------------------------------------------
    def _layout_robots(self, world: newton.ModelBuilder, robots: list[RobotInfo]) -> list[RobotLayout]:
        labels = list(world.joint_label)
        body_short = [label.rsplit("/", 1)[-1] for label in world.body_label]
        layouts, offset = [], 0
        for info in robots:
            missing = [p for p in info.joint_paths if p not in labels]
            if missing:
                raise AssetError(f"{info.prim_path}: joints {missing[:3]} were not imported by Newton")
            indices = [labels.index(p) for p in info.joint_paths]
            if indices != sorted(indices):
                raise AssetError(f"{info.prim_path}: Newton's joint order differs from the USD order")
            bodies = [i for i, label in enumerate(world.body_label) if label.startswith(info.prim_path + "/")]
            try:
                palm = world.body_label.index(f"{info.prim_path}/{info.palm_body}")
                tips = tuple(world.body_label.index(f"{info.prim_path}/{t}") for t in info.fingertip_bodies)
            except ValueError as error:
                raise AssetError(f"{info.prim_path}: palm or fingertip body missing from the model") from error
            layouts.append(RobotLayout(
                info, info.prim_path.rsplit("/", 1)[-1], offset, tuple(n.split("_", 1)[1] for n in info.joint_names),
                tuple(body_short[i].split("_", 1)[1] for i in bodies), palm, tips, tuple(bodies)))
            offset += len(info.joint_names)
        return layouts

    def _robot_indices(self, world: newton.ModelBuilder) -> tuple[np.ndarray, np.ndarray]:
        labels = list(world.joint_label)
        coords, dofs = [], []
        for robot in self.robots:
            for path in robot.info.joint_paths:
                j = labels.index(path)
                coords.append(world.joint_q_start[j])
                dofs.append(world.joint_qd_start[j])
        coords, dofs = np.asarray(coords), np.asarray(dofs)
        worlds = np.arange(self.num_worlds)[:, None]
        return coords[None] + worlds * self.coords_per_world, dofs[None] + worlds * self.dofs_per_world

    def _action_scales(self) -> np.ndarray:
        cfg = self.config.actions
        scales = []
        for robot in self.robots:
            for i, name in enumerate(robot.joint_names):
                default = cfg.arm_scale if i < ARM_JOINTS else cfg.hand_scale
                scales.append(cfg.joint_scales.get(name, default))
        return np.asarray(scales, dtype=np.float32)

    # --- views ----------------------------------------------------------------------------------
    def view(self) -> SimView:
        """The arrays task kernels read (see symdex.kernels.state)."""
        view = SimView()
        view.body_q, view.body_qd = self.state_0.body_q, self.state_0.body_qd
        view.joint_q, view.joint_qd = self.state_0.joint_q, self.state_0.joint_qd
        view.joint_target_q = self.control.joint_target_q
        view.joint_ke, view.joint_kd = self.model.joint_target_ke, self.model.joint_target_kd
        view.coord_index, view.dof_index = self.coord_index, self.dof_index
        view.joint_lower, view.joint_upper = self.joint_lower, self.joint_upper
        view.bodies_per_world = self.bodies_per_world
        view.agent_dofs = len(self.robots[0].joint_names)
        view.arm_dofs = ARM_JOINTS
        return view

    def robot_slice(self) -> slice:
        """The robots' coordinates within a world, which must be contiguous for zero-copy views."""
        first = int(self._robot_coords[0, 0])
        if not np.array_equal(self._robot_coords[0], np.arange(first, first + self.robot_dofs)):
            raise AssetError("robot joints are not contiguous in the world's coordinates")
        return slice(first, first + self.robot_dofs)

    def torch_views(self) -> dict[str, object]:
        """Zero-copy torch tensors over the current state (re-fetch after ``step`` swaps states)."""
        n = self.num_worlds
        s = self.robot_slice()
        q = wp.to_torch(self.state_0.joint_q).view(n, self.coords_per_world)
        qd = wp.to_torch(self.state_0.joint_qd).view(n, self.dofs_per_world)
        return {
            "joint_q": q[:, s],
            "joint_qd": qd[:, s],
            "joint_target_q": wp.to_torch(self.control.joint_target_q).view(n, self.coords_per_world)[:, s],
            "body_q": wp.to_torch(self.state_0.body_q).view(n, self.bodies_per_world, 7),
            "body_qd": wp.to_torch(self.state_0.body_qd).view(n, self.bodies_per_world, 6),
        }

    # --- stepping -----------------------------------------------------------------------------
    def apply_actions(self, actions: wp.array) -> None:
        """Turn (worlds, robot dofs) policy actions into PD targets, entirely on device."""
        cfg = self.config.actions
        wp.launch(
            relative_joint_targets,
            dim=(self.num_worlds, self.robot_dofs),
            inputs=[actions, self.action_scale, self.joint_lower, self.joint_upper, cfg.ema_alpha, cfg.clip,
                    self.coord_index, self.command, self.control.joint_target_q],
            device=self.device,
        )

    def add_contact_sensor(self, local_bodies: list[int], counterparts: list[int] | None = None):
        """Measure contact forces on these bodies (world-local indices) in every world: a Newton
        ``SensorContact`` refreshed after every policy step, with MuJoCo's own contact forces.

        ``total_force`` is the (worlds * len(local_bodies),) vec3 total per body, rows world by
        world; with ``counterparts`` (world-local bodies), ``force_matrix`` has one column per
        counterpart, in the given order (the force from that body alone, e.g. a fingertip's on an
        object)."""
        from newton.sensors import SensorContact

        n, per = self.num_worlds, self.bodies_per_world
        rows = [w * per + b for w in range(n) for b in local_bodies]
        kwargs = {}
        if counterparts is not None:
            kwargs["counterpart_bodies"] = [w * per + b for w in range(n) for b in counterparts]
        sensor = SensorContact(self.model, sensing_bodies=rows, request_contact_attributes=False, **kwargs)
        if counterparts is not None:
            columns = list(sensor.counterpart_indices[0]) if sensor.counterpart_indices else []
            if columns != sorted(counterparts):
                raise AssetError(f"contact sensor counterparts came out as {columns}, not {sorted(counterparts)}")
        if self.contacts is None:
            pipeline = newton.CollisionPipeline(self.model, rigid_contact_max=self.solver.get_max_contact_count(),
                                                soft_contact_max=0)
            self.contacts = pipeline.contacts()
            kinds = {SolverMuJoCo.ObservableKind.OVERFLOW, *sensor.solver_observable_kinds}
            self.observables = self.solver.observables(kinds=kinds, contacts=self.contacts)
        self.contact_sensors.append(sensor)
        return sensor

    @staticmethod
    def counterpart_columns(sensor, bodies: list[int]) -> list[int]:
        """The force-matrix columns of ``bodies`` (world-local) in a sensor from ``add_contact_sensor``."""
        return [list(sensor.counterpart_indices[0]).index(b) for b in bodies]

    def simulate(self) -> None:
        """``decimation`` physics substeps; the state ends in ``state_0``, the same buffers every call
        (a captured CUDA graph keeps the buffers it was recorded with)."""
        substeps = self.config.decimation
        self.step_overflow.zero_()
        for i in range(substeps):
            observables = self.observables if i == substeps - 1 else self._substep_observables
            self.solver.step(self.state_0, self.state_1, self.control, self.contacts, self.config.physics_dt,
                             observables=observables)
            wp.launch(_merge_overflow, dim=self.num_worlds, inputs=[observables.overflow, self.step_overflow],
                      device=self.device)
            if substeps % 2 == 1 and i == substeps - 1:
                self.state_0.assign(self.state_1)  # an odd count would otherwise end in the other buffers
            else:
                self.state_0, self.state_1 = self.state_1, self.state_0
        for sensor in self.contact_sensors:
            sensor.update(self.state_0, self.contacts, observables=self.observables)

    def step(self, actions) -> None:
        """One policy step: actions (worlds, robot dofs) as a warp array, torch tensor or array."""
        if not isinstance(actions, wp.array):
            if hasattr(actions, "__cuda_array_interface__") or type(actions).__module__.startswith("torch"):
                actions = wp.from_torch(actions.contiguous().float())
            else:
                actions = wp.array(np.asarray(actions, dtype=np.float32), dtype=float, device=self.device)
        if actions.shape != (self.num_worlds, self.robot_dofs):
            raise ValueError(f"actions must have shape {(self.num_worlds, self.robot_dofs)}, got {actions.shape}")
        self.apply_actions(actions)
        self.simulate()

    # --- resets -------------------------------------------------------------------------------
    def reset(self, world_mask, q, qd=None) -> None:
        """Set the robots' joints of the masked worlds (others untouched), PD targets included."""
        mask = np.append(np.asarray(world_mask, dtype=bool).reshape(self.num_worlds), False)
        q = np.asarray(q, dtype=np.float32).reshape(self.num_worlds, self.robot_dofs)
        qd = np.zeros_like(q) if qd is None else np.asarray(qd, dtype=np.float32).reshape(q.shape)
        self._reset_mask.assign(mask)
        self._reset_q.assign(q)
        self._reset_qd.assign(qd)
        self.reset_device()

    def reset_device(self) -> None:
        """Reset from the device buffers ``_reset_mask``/``_reset_q``/``_reset_qd`` (no host data)."""
        wp.launch(
            reset_robot_joints,
            dim=(self.num_worlds, self.robot_dofs),
            inputs=[self._reset_mask, self._reset_q, self._reset_qd, self.joint_lower, self.joint_upper,
                    self.coord_index, self.dof_index,
                    self.command, self.state_0.joint_q, self.state_0.joint_qd, self.control.joint_target_q],
            device=self.device,
        )
        wp.launch(
            articulation_mask_from_worlds,
            dim=self.model.articulation_count,
            inputs=[self._reset_mask, self.model.articulation_world, self._articulation_mask],
            device=self.device,
        )
        newton.eval_fk(self.model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0,
                       mask=self._articulation_mask)
        # Clears MuJoCo's warm start for the reset worlds; flags=0 keeps the joint values just written.
        self.solver.reset(self.state_0, world_mask=self._reset_mask, flags=0)

    def solver_state(self) -> dict[str, wp.array]:
        """What MuJoCo carries from one substep to the next besides the joint state: the
        acceleration warm start, (worlds, dofs). Its control and applied-force inputs are rewritten
        from Newton's control and state at every substep, and the rest of its data is recomputed.
        A checkpoint without it resumes from a cold warm start, which changes the first step."""
        return {"qacc_warmstart": self.solver.mjw_data.qacc_warmstart}

    # --- numpy accessors for tests and tools ----------------------------------------------------
    def robot_q(self) -> np.ndarray:
        return self.state_0.joint_q.numpy()[self._robot_coords]

    def robot_qd(self) -> np.ndarray:
        return self.state_0.joint_qd.numpy()[self._robot_dofs]

    def body_poses(self) -> np.ndarray:
        """(worlds, bodies, 7): position and quaternion (x, y, z, w) of every body."""
        return self.state_0.body_q.numpy().reshape(self.num_worlds, self.bodies_per_world, 7)

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.joint_lower.numpy(), self.joint_upper.numpy()


@wp.kernel
def _merge_overflow(substep: wp.array(dtype=int), step: wp.array(dtype=int)):
    w = wp.tid()
    step[w] = step[w] | substep[w]
