"""The language the scenes under usd/scenes are written in, and what the task scenes share: the
two tables with their robots (the bimanual ``tabletop`` and the ``four_arm_table``), helpers and
colours. Each task's scene is its folder's ``scene.py`` (``symdex/tasks/<task>/scene.py``, its
``SCENE``), whose sizes the task's kernels and scripts import; tools/author_usd.py writes the base
scenes here, every registered task's scene and the framework demo (tools/framework_demo.py).

A scene is robots placed on a table, and objects with their roles, shapes, masses and joints.
Roles: a robot; an object, which moves freely (RigidObject, a floating ArticulatedObject); a
fixture, which is static (Fixture) or welded to the world (a fixed ArticulatedObject). USD carries
the role as ``symdex:role`` on articulation roots, where physics alone cannot tell a robot from an
articulated object; a free body and a collider without one say what they are.

Units are SI (metres, kilograms, radians; rotations of robot placements in degrees, as USD's
rotateZ). Poses are (x, y, z) positions and (w, x, y, z) unit quaternions. The env frame has the
table top at z = 0 and the mirror plane y = 0: a scene is mirror-symmetric when every object is
its own image under y -> -y or has a mirrored partner.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import trimesh

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Friction = tuple[float, float, float]  # static, dynamic, restitution
IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)
ORIGIN: Vec3 = (0.0, 0.0, 0.0)
SHAPE_SIZES = {"box": 3, "capsule": 2, "cylinder": 2, "sphere": 1, "mesh": 0}


@dataclass(frozen=True)
class MeshSpec:
    """A mesh built by ``build`` (trimesh) and split by coacd into convex hulls, one collider each.

    ``hulls`` is the number of hulls the decomposition must give (authoring fails otherwise) and no
    hull has more than ``max_hull_vertices`` vertices. With ``mirror_y`` the recipe builds the
    y >= 0 half of a mesh symmetric under y -> -y, and its hulls are written with their mirror
    images: coacd's cuts of the whole mesh would not be symmetric, and neither would its contacts.
    """

    build: Callable[[], trimesh.Trimesh]
    hulls: int
    max_hull_vertices: int
    threshold: float = 0.05  # coacd's concavity bound
    seed: int = 0
    mirror_y: bool = False

    def __post_init__(self) -> None:
        if self.mirror_y and self.hulls % 2:
            raise ValueError(f"a mirrored mesh has an even hull count, got {self.hulls}")


@dataclass(frozen=True)
class Shape:
    """A collider in its body's frame. Sizes: box half extents; capsule and cylinder radius and the
    length of the cylindrical part along the local z-axis; sphere radius; a mesh has none."""

    name: str
    kind: str  # one of SHAPE_SIZES
    size: tuple[float, ...] = ()
    pos: Vec3 = ORIGIN
    rot: Quat = IDENTITY
    color: Vec3 = (0.5, 0.5, 0.5)
    mesh: MeshSpec | None = None

    def __post_init__(self) -> None:
        if self.kind not in SHAPE_SIZES or len(self.size) != SHAPE_SIZES[self.kind]:
            raise ValueError(f"shape {self.name}: {self.kind!r} with size {self.size}")
        if (self.mesh is None) != (self.kind != "mesh"):
            raise ValueError(f"shape {self.name}: a mesh spec goes with kind 'mesh' only")


@dataclass(frozen=True)
class Link:
    """A rigid body posed in its object's frame. Its mass is given as ``mass`` and ``inertia``
    (principal moments about the body's origin, along its axes), as ``mass`` alone (USD then takes
    the centre of mass and inertia from the colliders, scaled to the mass) or as ``density``."""

    name: str
    shapes: tuple[Shape, ...]
    pos: Vec3 = ORIGIN
    rot: Quat = IDENTITY
    mass: float | None = None
    inertia: Vec3 | None = None
    density: float | None = None

    def __post_init__(self) -> None:
        if (self.mass is None) == (self.density is None) or (self.inertia is not None and self.mass is None):
            raise ValueError(f"{self.name}: give mass (with or without inertia) or density")


@dataclass(frozen=True)
class RigidObject(Link):
    """A free body of the scene, placed in the env frame."""

    friction: Friction = (1.0, 1.0, 0.0)


@dataclass(frozen=True)
class Fixture:
    """Static colliders: no body, nothing moves them."""

    name: str
    shapes: tuple[Shape, ...]
    pos: Vec3 = ORIGIN
    rot: Quat = IDENTITY
    friction: Friction = (1.0, 1.0, 0.0)


@dataclass(frozen=True)
class Joint:
    """A revolute or prismatic joint of an articulated object, at ``anchor`` along ``axis`` (both in
    the object's frame, at q = 0). Its passive spring pulls towards q = 0; limits, stiffness,
    damping and dry friction are per radian or per metre."""

    name: str
    kind: str  # "revolute" | "prismatic"
    parent: str
    child: str
    axis: Vec3
    limits: tuple[float, float]
    anchor: Vec3 = ORIGIN
    stiffness: float = 0.0
    damping: float = 0.0
    friction: float = 0.0
    armature: float = 0.0
    # MuJoCo's time constant (s) of a critically damped limit; None keeps Newton's stiff, underdamped
    # default, on which a light flap driven into its stop chatters.
    limit_timeconst: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("revolute", "prismatic") or not self.limits[0] < self.limits[1]:
            raise ValueError(f"joint {self.name}: {self.kind!r} with limits {self.limits}")


@dataclass(frozen=True)
class ArticulatedObject:
    """Links connected by joints into a tree rooted at ``links[0]``, whose frame is the object's.
    A ``fixed`` one is welded to the world (a fixture), else its root floats (an object)."""

    name: str
    links: tuple[Link, ...]
    joints: tuple[Joint, ...]
    pos: Vec3 = ORIGIN
    rot: Quat = IDENTITY
    fixed: bool = True
    friction: Friction = (1.0, 1.0, 0.0)

    @property
    def role(self) -> str:
        return "fixture" if self.fixed else "object"

    def __post_init__(self) -> None:
        if self.links[0].pos != ORIGIN or self.links[0].rot != IDENTITY:
            raise ValueError(f"{self.name}: the root link's frame is the object's")
        names = {link.name for link in self.links}
        if any(j.parent not in names or j.child not in names for j in self.joints):
            raise ValueError(f"{self.name}: a joint names a link the object does not have")


@dataclass(frozen=True)
class RobotPlacement:
    """A robot of usd/robots ("right" or "left") referenced into the scene at ``pos``."""

    name: str
    robot: str
    pos: Vec3
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Scene:
    """usd/scenes/<name>.usda: a table, robots and objects; or a ``base`` scene (a sublayer) and
    objects added to it. ``multiccd`` turns on MuJoCo's multi-point convex contacts: a mesh hull or
    a cylinder resting on a face otherwise touches it at one point and rocks."""

    name: str
    objects: tuple[RigidObject | ArticulatedObject | Fixture, ...] = ()
    base: str | None = None
    table: tuple[float, float] | None = None  # the top's x and y size
    robots: tuple[RobotPlacement, ...] = ()
    multiccd: bool = False

    def __post_init__(self) -> None:
        if self.base is not None and (self.table or self.robots):
            raise ValueError(f"scene {self.name}: the table and robots come with its base {self.base}")


CLEARANCE = 0.0005  # a resting object starts this far above the table (or the floor it stands on)
WOOD, TRAY, STEEL = (0.62, 0.45, 0.3), (0.72, 0.55, 0.38), (0.7, 0.7, 0.72)  # colours


def box(name: str, center: Vec3, half: Vec3, color: Vec3) -> Shape:
    return Shape(name, "box", half, center, color=color)


def box_inertia(mass: float, half: tuple[float, float, float]) -> np.ndarray:
    """A solid box's inertia about its centre, along its axes."""
    x, y, z = (2 * h for h in half)
    return np.diag([mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12])


def quat_mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


# --- the bimanual table and the four-arm table ----------------------------------------------------
TABLE_SIZE = (0.8, 1.2)  # x, y: the 1.2 x 0.8 m top, long side across the two arms
ROBOT_BASES = {"right": (-0.274, -0.475, 0.01), "left": (-0.274, 0.475, 0.01)}
FOUR_ARM_TABLE = 1.2
FOUR_ARM_BASE = (-0.55, 0.0, 0.01)  # arm 0; arm k is turned k quarter turns about the table's centre


def _four_arms() -> tuple[RobotPlacement, ...]:
    placements = []
    for k in range(4):
        angle = math.pi / 2 * k
        x, y, z = FOUR_ARM_BASE
        position = (x * math.cos(angle) - y * math.sin(angle), x * math.sin(angle) + y * math.cos(angle), z)
        placements.append(RobotPlacement(f"arm{k}", "right", position, 90.0 * k))
    return tuple(placements)


TABLETOP = Scene("tabletop", table=TABLE_SIZE,
                 robots=tuple(RobotPlacement(f"{side}_robot", side, pos) for side, pos in ROBOT_BASES.items()))
FOUR_ARM = Scene("four_arm_table", table=(FOUR_ARM_TABLE, FOUR_ARM_TABLE), robots=_four_arms())
BASE_SCENES = (TABLETOP, FOUR_ARM)  # the scenes task scenes are based on
