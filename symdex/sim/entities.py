"""Scene objects by handle: a body's indices in every world's arrays, resolved once by prim path.

Tasks name their objects (``/World/box``); ``RigidObject.find`` resolves the body, its free joint's
coordinates and dofs, its shapes and its nominal mass and inertia from the model, and checks that
the object is what the task expects. Per-world indices are ``w * per_world + local``.
"""

from __future__ import annotations

from dataclasses import dataclass

import newton
import numpy as np
import warp as wp

from ..kernels.randomization import ObjectArrays, PoseRanges
from .assets import AssetError
from .simulation import Simulation


@dataclass(frozen=True)
class RigidObject:
    """A free rigid body of the scene (world-local indices)."""

    path: str
    body: int
    coord: int  # first of its free joint's 7 coordinates (position, quaternion x y z w)
    dof: int  # first of its free joint's 6 dofs
    shapes: tuple[int, ...]  # its collision shapes
    mass: float  # nominal, as authored
    inertia: np.ndarray  # (3, 3) about the centre of mass, as authored

    @staticmethod
    def find(sim: Simulation, path: str) -> RigidObject:
        labels = sim.world_body_labels
        if path not in labels:
            raise AssetError(f"scene {sim.scene_file.name} has no body {path}; its bodies outside the robots are "
                             f"{[b for b in labels if not any(b.startswith(r.info.prim_path) for r in sim.robots)]}")
        model, body = sim.model, labels.index(path)
        joints = np.flatnonzero(model.joint_child.numpy()[: len(sim.world_joint_labels)] == body)
        if len(joints) != 1 or model.joint_type.numpy()[joints[0]] != int(newton.JointType.FREE):
            raise AssetError(f"{path} is not a free rigid body (its joint is not a free joint)")
        shapes_per_world = len(model.shape_body.numpy()) // sim.num_worlds
        # Newton keeps a visual copy of each approximated mesh collider; it does not collide.
        colliding = model.shape_flags.numpy()[:shapes_per_world] & int(newton.ShapeFlags.COLLIDE_SHAPES)
        shapes = tuple(int(s) for s in np.flatnonzero((model.shape_body.numpy()[:shapes_per_world] == body)
                                                      & (colliding != 0)))
        if not shapes:
            raise AssetError(f"{path} has no collision shape")
        return RigidObject(path, body, int(model.joint_q_start.numpy()[joints[0]]),
                           int(model.joint_qd_start.numpy()[joints[0]]), shapes,
                           float(model.body_mass.numpy()[body]), model.body_inertia.numpy()[body].astype(np.float64))

    def half_extents(self, sim: Simulation) -> tuple[float, float, float]:
        """Its first shape's half extents (a box's; a sphere or capsule has its radius first)."""
        return tuple(float(h) for h in sim.model.shape_scale.numpy()[self.shapes[0]])

    def bodies(self, sim: Simulation) -> wp.array:
        """(worlds,) its body's index in every world's body arrays."""
        return wp.array(np.arange(sim.num_worlds) * sim.bodies_per_world + self.body, dtype=int, device=sim.device)


class ObjectSet:
    """A task's free rigid objects, in the order the task names them, with the device arrays the
    reset, randomisation and push kernels read (symdex.kernels.randomization.ObjectArrays)."""

    def __init__(self, sim: Simulation, paths: list[str]) -> None:
        self.sim = sim
        self.objects = [RigidObject.find(sim, path) for path in paths]
        dev = sim.device
        arrays = ObjectArrays()
        arrays.body = wp.array([o.body for o in self.objects], dtype=int, device=dev)
        arrays.coord = wp.array([o.coord for o in self.objects], dtype=int, device=dev)
        arrays.dof = wp.array([o.dof for o in self.objects], dtype=int, device=dev)
        arrays.mass = wp.array([o.mass for o in self.objects], dtype=float, device=dev)
        arrays.inertia = wp.array(np.stack([o.inertia for o in self.objects]).astype(np.float32), dtype=wp.mat33,
                                  device=dev)
        arrays.bodies_per_world = sim.bodies_per_world
        arrays.coords_per_world = sim.coords_per_world
        arrays.dofs_per_world = sim.dofs_per_world
        self.arrays = arrays

    def __len__(self) -> int:
        return len(self.objects)

    def pose_ranges(self, ranges: list[tuple]) -> PoseRanges:
        """Per object (x range, y range, yaw range, rest height of its centre[, its orientation before
        the yaw as a quaternion x, y, z, w]), for reset_object_poses."""
        if len(ranges) != len(self):
            raise ValueError(f"{len(ranges)} pose ranges for {len(self)} objects")
        dev = self.sim.device
        out = PoseRanges()
        out.x, out.y, out.yaw = (wp.array([r[k] for r in ranges], dtype=wp.vec2, device=dev) for k in range(3))
        out.z = wp.array([r[3] for r in ranges], dtype=float, device=dev)
        out.rotation = wp.array([r[4] if len(r) > 4 else (0.0, 0.0, 0.0, 1.0) for r in ranges], dtype=wp.quat,
                                device=dev)
        return out

    def friction_shapes(self) -> wp.array:
        """(worlds, shapes): the objects' and the robots' collision shapes in every world, the shapes
        one friction draw per world applies to (the release randomises both)."""
        sim = self.sim
        shape_body = sim.model.shape_body.numpy()
        per_world = len(shape_body) // sim.num_worlds
        robot_bodies = {b for r in sim.robots for b in r.link_bodies}
        rubbing = sorted({i for i in range(per_world) if shape_body[i] in robot_bodies}
                         | {s for o in self.objects for s in o.shapes})
        return wp.array(np.arange(sim.num_worlds)[:, None] * per_world + np.asarray(rubbing)[None], dtype=int,
                        device=sim.device)

    def nominal_params(self, friction: float) -> wp.array:
        """(worlds, objects + 1): each object's authored mass, then ``friction``, in every world."""
        row = [o.mass for o in self.objects] + [friction]
        return wp.array(np.tile(row, (self.sim.num_worlds, 1)).astype(np.float32), dtype=float, device=self.sim.device)


@dataclass(frozen=True)
class ObjectJoint:
    """One joint of an articulated object (world-local indices; limits in metres or radians)."""

    index: int
    coord: int
    dof: int
    lower: float
    upper: float


@dataclass(frozen=True)
class Articulation:
    """An articulated object of the scene: the joint of its root (fixed to the world, or free) and its
    other joints by name, its bodies by link name (world-local indices)."""

    path: str
    root_joint: int
    fixed: bool
    bodies: dict[str, int]
    joints: dict[str, ObjectJoint]

    @staticmethod
    def find(sim: Simulation, path: str) -> Articulation:
        model, labels = sim.model, sim.world_joint_labels
        bodies = {label.rsplit("/", 1)[-1]: b for b, label in enumerate(sim.world_body_labels)
                  if label.startswith(path + "/")}
        parent, child, kind = model.joint_parent.numpy(), model.joint_child.numpy(), model.joint_type.numpy()
        # A floating root's free joint is Newton's own, labelled outside the object: found by its child.
        mine = [j for j, label in enumerate(labels)
                if label.startswith(path + "/") or (parent[j] < 0 and child[j] in bodies.values())]
        if not mine:
            raise AssetError(f"scene {sim.scene_file.name} has no articulated object {path}")
        roots = [j for j in mine if parent[j] < 0]
        if len(roots) != 1 or kind[roots[0]] not in (int(newton.JointType.FIXED), int(newton.JointType.FREE)):
            raise AssetError(f"{path}: expected one root joint, fixed to the world or free, found {roots}")
        q_start, qd_start = model.joint_q_start.numpy(), model.joint_qd_start.numpy()
        lower, upper = model.joint_limit_lower.numpy(), model.joint_limit_upper.numpy()
        joints = {labels[j].rsplit("/", 1)[-1]: ObjectJoint(j, int(q_start[j]), int(qd_start[j]),
                                                            float(lower[qd_start[j]]), float(upper[qd_start[j]]))
                  for j in mine if j != roots[0]}
        return Articulation(path, roots[0], kind[roots[0]] == int(newton.JointType.FIXED), bodies, joints)
