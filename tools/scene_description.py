"""The scenes under usd/scenes as data: robots placed on a table, and objects with their roles,
shapes, masses and joints. tools/author_usd.py writes every entry of SCENES.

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
from functools import partial

import numpy as np
import trimesh

from robot_description import box_inertia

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


def half_bowl(radius: float, height: float, floor: float, wall: float, sections: int = 16, rings: int = 6
              ) -> trimesh.Trimesh:
    """The y >= 0 half of a bowl, closed by its cut face: a flat floor of radius ``floor`` curving up
    to the rim at ``radius``, ``height``; ``wall`` thick. Built as a revolved strip of (outer, inner)
    profile point pairs, so the cut faces are quads and no polygon triangulation is needed."""
    phis = np.linspace(0.0, math.pi / 2, rings + 1)
    outer = [(0.0, 0.0)] + [(floor + (radius - floor) * math.sin(p), height * (1 - math.cos(p))) for p in phis]
    inner = [(0.0, wall)] + [(floor + (radius - floor - wall) * math.sin(p), wall + (height - wall) * (1 - math.cos(p)))
                             for p in phis]
    angles = np.linspace(0.0, math.pi, sections + 1)
    vertices, index = [], {}

    def vertex(side: int, i: int, k: int) -> int:
        key = (side, i, 0 if i == 0 else k)  # the profile's first points lie on the axis
        if key not in index:
            index[key] = len(vertices)
            r, z = (outer, inner)[side][i]
            vertices.append((r * math.cos(angles[key[2]]), r * math.sin(angles[key[2]]), z))
        return index[key]

    faces = []

    def quad(a: int, b: int, c: int, d: int) -> None:
        faces.extend(t for t in ((a, b, c), (a, c, d)) if len(set(t)) == 3)

    last = len(outer) - 1
    for k in range(sections):
        for i in range(last):
            quad(vertex(0, i, k), vertex(0, i + 1, k), vertex(0, i + 1, k + 1), vertex(0, i, k + 1))
            quad(vertex(1, i, k), vertex(1, i, k + 1), vertex(1, i + 1, k + 1), vertex(1, i + 1, k))
        quad(vertex(0, last, k), vertex(1, last, k), vertex(1, last, k + 1), vertex(0, last, k + 1))
    for i in range(last):
        quad(vertex(0, i, 0), vertex(1, i, 0), vertex(1, i + 1, 0), vertex(0, i + 1, 0))
        quad(vertex(0, i, sections), vertex(0, i + 1, sections), vertex(1, i + 1, sections), vertex(1, i, sections))
    mesh = trimesh.Trimesh(np.asarray(vertices), np.asarray(faces))
    trimesh.repair.fix_normals(mesh)
    if not mesh.is_volume:
        raise ValueError("the half bowl is not a closed, consistently wound volume")
    return mesh


def _box(name: str, center: Vec3, half: Vec3, color: Vec3) -> Shape:
    return Shape(name, "box", half, center, color=color)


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

# --- box-lift ------------------------------------------------------------------------------------
# A cardboard tote: 0.2 x 0.3 x 0.15 m, 0.3 kg (the middle of the release's [0.1, 0.5] kg mass
# randomisation), long side between the hands; friction at the middle of the [0.24, 1.6] range.
BOX_HALF = (0.1, 0.15, 0.075)
BOX_MASS = 0.3
BOX_LIFT = Scene("box_lift", base="tabletop", objects=(
    RigidObject("box", (_box("collision", ORIGIN, BOX_HALF, (0.75, 0.55, 0.25)),), pos=(0.1, 0.0, BOX_HALF[2]),
                mass=BOX_MASS, inertia=tuple(np.diag(box_inertia(BOX_MASS, BOX_HALF))), friction=(0.92, 0.92, 0.0)),
))

# --- table-clean ---------------------------------------------------------------------------------
# The release's cubes (Isaac's 0.06 m DexCube at scale 1.2, 0.11 kg) on either side and a tote
# between the hands: an open box of 0.16 x 0.24 x 0.12 m with 1 cm walls, its origin at the bottom
# centre (tasks.md 1.1 estimates 0.14 x 0.20, weakly: two 0.072 m cubes then have 2 cm to spare
# across it, less than a hand places a cube to). The tote is a free 5 kg body rather than the
# release's kinematic one, so that a reset can move it in every world.
CUBE_HALF = 0.036
CUBE_MASS = 0.11
TOTE_OUTER = (0.08, 0.12, 0.06)  # half extents
TOTE_WALL = 0.01
TOTE_MASS = 5.0
CUBE, TOTE_COLOR = (0.85, 0.3, 0.25), (0.35, 0.55, 0.4)


def _tote() -> RigidObject:
    hx, hy, hz = TOTE_OUTER
    t = TOTE_WALL / 2
    return RigidObject("tote", (
        _box("floor", (0.0, 0.0, t), (hx, hy, t), TOTE_COLOR),
        _box("wall_far", (hx - t, 0.0, hz), (t, hy, hz), TOTE_COLOR),
        _box("wall_near", (-(hx - t), 0.0, hz), (t, hy, hz), TOTE_COLOR),
        _box("wall_left", (0.0, hy - t, hz), (hx - TOTE_WALL, t, hz), TOTE_COLOR),
        _box("wall_right", (0.0, -(hy - t), hz), (hx - TOTE_WALL, t, hz), TOTE_COLOR),
    ), pos=(0.10, 0.0, 0.0005), mass=TOTE_MASS, friction=(1.0, 1.0, 0.0))


def _cube(name: str, y: float) -> RigidObject:
    half = (CUBE_HALF,) * 3
    return RigidObject(name, (_box("collision", ORIGIN, half, CUBE),), pos=(0.125, y, CUBE_HALF + 0.0005),
                       mass=CUBE_MASS, inertia=tuple(np.diag(box_inertia(CUBE_MASS, half))), friction=(1.0, 1.0, 0.0))


TABLE_CLEAN = Scene("table_clean", base="tabletop", objects=(_cube("cube_a", -0.35), _cube("cube_b", 0.35), _tote()))

WOOD, TRAY, STEEL = (0.62, 0.45, 0.3), (0.72, 0.55, 0.38), (0.7, 0.7, 0.72)  # colours

# --- drawer-insert -------------------------------------------------------------------------------
# tasks.md 2.1's stand-ins (the release's toy dog and drawer are external assets): a toy of two boxes,
# mirror-symmetric about its own xz-plane (0.11 kg), and a cabinet of 1 cm boards, open at its front
# (local +x; the cabinet is turned 180 degrees to face the arms), its origin at its centre, with a
# tray that slides out along local +x (0 closed to 0.25 m open) and a bar handle 5 cm proud of its
# centred front panel, 0.16 m wide: the 4 cm behind the bar and 0.12 m between its posts take an
# Allegro hand's curled fingertips (2.4 cm across, the index to ring span 9 cm), which the reference's
# 0.10 m bar 3 cm proud would not. The slide has no spring: a drawer that closes itself (the release's 10 N/m
# drive to 0) leaves nothing for the closing arm to do; 2 N of dry friction keeps it where a hand
# leaves it.
TOY = (0.9, 0.75, 0.2)
DRAWER_CABINET = (0.40, 0.10, 0.10)  # the release's, for the right arm placing the toy
DRAWER_TRAVEL_INSERT = 0.25
CABINET_OUTER = (0.15, 0.15, 0.10)  # half extents: 0.30 x 0.30 x 0.20 m
BOARD = 0.01
HANDLE_PROUD = 0.05
HANDLE_HALF_WIDTH = 0.08
TRAY_MASS = 0.5


def _toy() -> RigidObject:
    return RigidObject("toy", (
        _box("body", ORIGIN, (0.045, 0.0225, 0.02), TOY),
        _box("head", (0.0325, 0.0, 0.0325), (0.0225, 0.0225, 0.0225), TOY),
    ), pos=(0.05, -0.35, 0.0205), mass=0.11, friction=(1.0, 1.0, 0.0))


def _drawer_cabinet() -> ArticulatedObject:
    hx, hy, hz = CABINET_OUTER
    t = BOARD / 2
    carcass = Link("carcass", (
        _box("bottom", (0.0, 0.0, -hz + t), (hx, hy, t), WOOD),
        _box("top", (0.0, 0.0, hz - t), (hx, hy, t), WOOD),
        _box("side_left", (0.0, hy - t, 0.0), (hx, t, hz - BOARD), WOOD),
        _box("side_right", (0.0, -(hy - t), 0.0), (hx, t, hz - BOARD), WOOD),
        _box("back", (-(hx - t), 0.0, 0.0), (t, hy - BOARD, hz - BOARD), WOOD),
    ), density=600.0)
    # The tray: 0.27 x 0.27 x 0.12 m inside the carcass with 5 mm to spare, its front panel 0.30 x 0.18.
    depth, width, wall = 0.135, 0.135, 0.06
    floor_z, centre_x = -hz + BOARD + 0.005 + t, hx - depth
    tray = Link("tray", (
        _box("floor", (centre_x, 0.0, floor_z), (depth, width, t), TRAY),
        _box("back", (centre_x - depth + t, 0.0, floor_z + wall), (t, width, wall), TRAY),
        _box("side_left", (centre_x, width - t, floor_z + wall), (depth, t, wall), TRAY),
        _box("side_right", (centre_x, -(width - t), floor_z + wall), (depth, t, wall), TRAY),
        _box("front", (hx - t, 0.0, 0.0), (t, hy, 0.09), TRAY),
        _box("handle", (hx + HANDLE_PROUD, 0.0, 0.0), (0.01, HANDLE_HALF_WIDTH, 0.01), STEEL),
        _box("handle_left", (hx + HANDLE_PROUD / 2, HANDLE_HALF_WIDTH - 0.01, 0.0), (HANDLE_PROUD / 2, 0.01, 0.01),
             STEEL),
        _box("handle_right", (hx + HANDLE_PROUD / 2, -(HANDLE_HALF_WIDTH - 0.01), 0.0),
             (HANDLE_PROUD / 2, 0.01, 0.01), STEEL),
    ), mass=TRAY_MASS)
    slide = Joint("slide", "prismatic", "carcass", "tray", axis=(1.0, 0.0, 0.0), limits=(0.0, DRAWER_TRAVEL_INSERT),
                  damping=1.0, friction=2.0)
    return ArticulatedObject("cabinet", (carcass, tray), (slide,), pos=DRAWER_CABINET, rot=(0.0, 0.0, 0.0, 1.0))


DRAWER_INSERT = Scene("drawer_insert", base="tabletop", objects=(_toy(), _drawer_cabinet()))

# --- threading -----------------------------------------------------------------------------------
# tasks.md 3.1's stand-ins (the release's meshes are external): a 0.09 m cube with a 0.03 m square
# hole along its local z, of four boxes, 0.2 kg; and a drill of boxes with a pin on its chuck, its
# frame x towards the back, the bit towards -x, z up, origin at the body's centre, 0.5 kg. Both are
# mirror-symmetric about their local xz-planes (a real drill is only nearly so).
HOLED_HALF = 0.045
HOLE_HALF = 0.015
PIN_RADIUS = 0.006
METAL, PLASTIC = (0.55, 0.55, 0.6), (0.2, 0.45, 0.8)


def _holed_cube() -> RigidObject:
    a, b = HOLED_HALF, HOLE_HALF
    slab, post = ((a - b) / 2, a, a), (b, (a - b) / 2, a)
    centre = (a + b) / 2
    return RigidObject("holed_cube", (
        _box("wall_px", (centre, 0.0, 0.0), slab, PLASTIC),
        _box("wall_nx", (-centre, 0.0, 0.0), slab, PLASTIC),
        _box("wall_py", (0.0, centre, 0.0), post, PLASTIC),
        _box("wall_ny", (0.0, -centre, 0.0), post, PLASTIC),
    ), pos=(0.10, -0.30, HOLED_HALF + 0.0005), rot=(math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0), mass=0.2,
        friction=(1.0, 1.0, 0.0))


def _drill() -> RigidObject:
    return RigidObject("drill", (
        _box("battery", (0.025, 0.0, -0.045), (0.055, 0.03, 0.015), PLASTIC),
        _box("handle", (0.04, 0.0, 0.0), (0.0175, 0.015, 0.035), PLASTIC),
        _box("housing", (-0.01, 0.0, 0.07), (0.08, 0.025, 0.03), PLASTIC),
        _box("chuck", (-0.105, 0.0, 0.07), (0.015, 0.015, 0.015), METAL),
        # The pin along -x from the chuck: a capsule's axis is its local z, turned onto x.
        Shape("pin", "capsule", (PIN_RADIUS, 0.03 - 2 * PIN_RADIUS), (-0.135, 0.0, 0.07),
              (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0), METAL),
    ), pos=(0.15, 0.20, 0.0605), rot=(math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)), mass=0.5, friction=(1.0, 1.0, 0.0))


THREADING = Scene("threading", base="tabletop", objects=(_holed_cube(), _drill()))

# --- bowl-stir ------------------------------------------------------------------------------------
# tasks.md 4.1's stand-ins (the release's bowl and rotary egg-beater are external meshes; a rotary
# beater is chiral, so a whisk takes its place). The bowl is boxes, not coacd hulls: an 18 mm floor
# box and 16 flared 8 mm wall boxes from 0.08 m at the floor to 0.115 m at the 0.08 m rim, 1.0 kg,
# its origin at the bottom centre; the walls stop 16 mm above the table, so only the floor's four
# corners touch it (the floor's corners reach past the walls' foot on the diagonals). Boxes collide
# with spheres and boxes on MuJoCo's cheap primitive paths and keep the three 0.03 m balls in (a
# 44-hull mesh bowl cost twice as much per step and held ~34 contacts at rest, tasks.md 9.3). The
# whisk's frame has +z from its head to its handle, its origin on the axis 0.24 m above the head's tip:
# a 0.18 m handle capsule of radius 0.012 ending in a 0.024 m knob, and a head of four 0.05 x 0.12 m
# blades through its axis, 45 degrees apart (so it is its own image under either mirror), 0.25 kg.
BOWL_RIM = 0.115  # inner radius at the rim
BOWL_FOOT = 0.08  # inner radius at the floor
BOWL_DEPTH = 0.08  # rim height above the table
BOWL_FLOOR = 0.018
BOWL_WALL_THICKNESS = 0.008
BOWL_WALLS = 16
BOWL_MASS = 1.0
STIR_BALL_RADIUS = 0.03
STIR_BALL_MASS = 0.1
STIR_BALL_RING = 0.042  # the balls' start: this far from the bowl's axis, 120 degrees apart
WHISK_TIP = 0.24  # the head's tip below the whisk's origin
WHISK_HANDLE = (0.012, 0.18)  # radius, length
WHISK_BLADE = (0.002, 0.025, 0.06)  # half extents of one blade (thickness, width, length)
WHISK_MASS = 0.25
WHISK_KNOB = 0.024  # radius
CERAMIC, RUBBER = (0.85, 0.85, 0.8), (0.9, 0.45, 0.15)
BOWL_STIR_X = 0.15  # the authored bowl, on the mirror plane


def _stir_bowl() -> RigidObject:
    slope = math.atan2(BOWL_RIM - BOWL_FOOT, BOWL_DEPTH - BOWL_FLOOR)
    t = BOWL_WALL_THICKNESS / 2
    overlap = 0.001  # the walls reach this far into the floor along their slope: no seam for a ball
    length = math.hypot(BOWL_RIM - BOWL_FOOT, BOWL_DEPTH - BOWL_FLOOR) + overlap
    # The inner face's midpoint, then out by half the thickness along the wall's normal.
    r_mid = 0.5 * (BOWL_RIM + BOWL_FOOT) - 0.5 * overlap * math.sin(slope) + t * math.cos(slope)
    z_mid = 0.5 * (BOWL_DEPTH + BOWL_FLOOR) - 0.5 * overlap * math.cos(slope) - t * math.sin(slope)
    half_width = 1.05 * (BOWL_RIM + BOWL_WALL_THICKNESS) * math.tan(math.pi / BOWL_WALLS)  # overlapping at the rim
    shapes = [_box("floor", (0.0, 0.0, BOWL_FLOOR / 2), (BOWL_FOOT, BOWL_FOOT, BOWL_FLOOR / 2), CERAMIC)]
    for i in range(BOWL_WALLS):
        phi = 2 * math.pi * i / BOWL_WALLS
        # Turned to face the axis (yaw phi), then tilted outward by the slope (about its local y).
        yaw = (math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2))
        tilt = (math.cos(slope / 2), 0.0, math.sin(slope / 2), 0.0)
        rot = _quat_mul(yaw, tilt)
        shapes.append(Shape(f"wall{i:02d}", "box", (t, half_width, length / 2),
                            (r_mid * math.cos(phi), r_mid * math.sin(phi), z_mid), rot, CERAMIC))
    return RigidObject("bowl", tuple(shapes), pos=(BOWL_STIR_X, 0.0, 0.0005), mass=BOWL_MASS, friction=(0.8, 0.8, 0.0))


def _quat_mul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _stir_ball(name: str, angle: float) -> RigidObject:
    a = math.radians(angle)
    return RigidObject(name, (Shape("collision", "sphere", (STIR_BALL_RADIUS,), color=(0.8, 0.15, 0.2)),),
                       pos=(BOWL_STIR_X + STIR_BALL_RING * math.cos(a), STIR_BALL_RING * math.sin(a),
                            0.0005 + BOWL_FLOOR + STIR_BALL_RADIUS + 0.0005),
                       mass=STIR_BALL_MASS, friction=(1.0, 1.0, 0.0))


def _whisk() -> RigidObject:
    radius, handle = WHISK_HANDLE
    head_z = -WHISK_TIP + WHISK_BLADE[2]
    # Four blades through the axis, 45 degrees apart (a blade is wide along its local y).
    blades = [Shape(f"blade{i}", "box", WHISK_BLADE, (0.0, 0.0, head_z),
                    (math.cos(math.pi * i / 8), 0.0, 0.0, math.sin(math.pi * i / 8)), STEEL) for i in range(4)]
    # The handle's capsule (its axis is its local z) from the head's top up.
    handle_z = -WHISK_TIP + 2 * WHISK_BLADE[2] + handle / 2
    return RigidObject("whisk", (
        *blades, Shape("handle", "capsule", (radius, handle - 2 * radius), (0.0, 0.0, handle_z), color=RUBBER),
        # A knob as wide as the head at the handle's end: lying, the handle clears the table for a pinch.
        Shape("knob", "sphere", (WHISK_KNOB,), (0.0, 0.0, handle_z + handle / 2 - WHISK_KNOB), color=RUBBER),
    # Lying along x on the mirror plane in front of the bowl, its head towards the robots (a task
    # resets it where it wants it).
    ), pos=(-0.06, 0.0, 0.06), rot=(math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0), mass=WHISK_MASS,
        friction=(1.0, 1.0, 0.0))


BOWL_STIR = Scene("bowl_stir", base="tabletop", objects=(
    _stir_bowl(), _whisk(), *(_stir_ball(f"ball{i}", 120.0 * i) for i in range(3)),
))

# --- four-arm box -----------------------------------------------------------------------------------
# tasks.md section 6 gives no sizes; ours: a cardboard box of 0.24 x 0.24 x 0.14 m (1 cm walls, open
# top, 4 kg: heavy enough that the flap arms' pushes do not slide it) at the table's centre, with two
# 6 mm flaps of 0.235 x 0.118 m hinged along x at the top of its -y and +y walls. Closed (q = 0)
# they lie on the rim and meet over the middle with 4 mm to spare; they open outward up to 1.9 rad
# (109 degrees, leaning over their wall towards the flap arm), where a constant opening torque (the
# task's) holds them. Flap b is flap a turned half a turn about the box's z-axis, so the box is its own
# image under two quarter turns and a quarter turn hands the flaps to the other pair of arms. Two of
# table-clean's 0.072 m cubes start between the box and the picking arms, each the other's image under
# the half turn: carried straight in, they pass between the open flaps. The task places everything
# per world.
CARDBOARD = (0.76, 0.6, 0.4)
FOUR_ARM_BOX_OUTER = (0.12, 0.12, 0.14)  # half x, half y, full height
FOUR_ARM_BOX_WALL = 0.01
FOUR_ARM_BOX_MASS = 4.0
FLAP_LENGTH = 0.118  # from its hinge to its free edge
FLAP_HALF_WIDTH = 0.1175
FLAP_THICKNESS = 0.006
FLAP_MASS = 0.05
FLAP_OPEN = 1.9  # rad, its upper limit
FOUR_ARM_CUBE = (-0.27, 0.0)  # cube_a's start (x, y); cube_b's is its half-turn image


def _flap(name: str, side: float) -> Link:
    """A flap hinged at the top of the box's wall on the ``side`` (-1: -y, +1: +y) of y, its frame at
    the hinge with local +y across the box (turned half a turn for +y) and its shape lying towards it."""
    hx, hy, h = FOUR_ARM_BOX_OUTER
    return Link(name, (_box("board", (0.0, FLAP_LENGTH / 2, FLAP_THICKNESS / 2),
                            (FLAP_HALF_WIDTH, FLAP_LENGTH / 2, FLAP_THICKNESS / 2), CARDBOARD),),
                pos=(0.0, side * hy, h), rot=IDENTITY if side < 0 else (0.0, 0.0, 0.0, 1.0), mass=FLAP_MASS)


def _flap_box() -> ArticulatedObject:
    hx, hy, h = FOUR_ARM_BOX_OUTER
    t = FOUR_ARM_BOX_WALL / 2
    carcass = Link("carcass", (
        _box("floor", (0.0, 0.0, t), (hx, hy, t), CARDBOARD),
        _box("wall_nx", (-(hx - t), 0.0, h / 2), (t, hy - FOUR_ARM_BOX_WALL, h / 2), CARDBOARD),
        _box("wall_px", (hx - t, 0.0, h / 2), (t, hy - FOUR_ARM_BOX_WALL, h / 2), CARDBOARD),
        _box("wall_ny", (0.0, -(hy - t), h / 2), (hx, t, h / 2), CARDBOARD),
        _box("wall_py", (0.0, hy - t, h / 2), (hx, t, h / 2), CARDBOARD),
    ), mass=FOUR_ARM_BOX_MASS)
    hinges = tuple(Joint(f"hinge_{name}", "revolute", "carcass", f"flap_{name}", axis=(-side, 0.0, 0.0),
                         limits=(0.0, FLAP_OPEN), anchor=(0.0, side * hy, h), damping=0.02, armature=0.001,
                         limit_timeconst=0.02)
                   for name, side in (("a", -1.0), ("b", 1.0)))
    return ArticulatedObject("box", (carcass, _flap("flap_a", -1.0), _flap("flap_b", 1.0)), hinges,
                             pos=(0.0, 0.0, 0.0005), fixed=False, friction=(1.0, 1.0, 0.0))


def _four_arm_cube(name: str, turn: float) -> RigidObject:
    half = (CUBE_HALF,) * 3
    x, y = FOUR_ARM_CUBE
    return RigidObject(name, (_box("collision", ORIGIN, half, CUBE),), pos=(turn * x, turn * y, CUBE_HALF + 0.0005),
                       mass=CUBE_MASS, inertia=tuple(np.diag(box_inertia(CUBE_MASS, half))), friction=(1.0, 1.0, 0.0))


FOUR_ARM_BOX = Scene("four_arm_box", base="four_arm_table",
                     objects=(_four_arm_cube("cube_a", 1.0), _four_arm_cube("cube_b", -1.0), _flap_box()))

# --- handover ------------------------------------------------------------------------------------
# tasks.md 5.1's stand-in for the release's orange bottle (an external asset): 0.24 m tall, a body
# of radius 0.035 m up to 0.19 m and a neck of radius 0.015 m above, its origin at the centre and
# local z towards the cap. It stands on a thin square base plate, whose box-box contacts with the
# table are exactly mirror-symmetric (a cylinder gets one contact on a box in MuJoCo Warp, and a
# standing prism mesh, collided by GJK, rocked differently from its mirror image); the body's
# cylinder ends a millimetre above the plate's underside. 0.25 kg (the middle of the paper's
# [0.1, 0.4] kg range) with a solid cylinder's inertia about the origin.
BOTTLE_HEIGHT = 0.24
BOTTLE_RADIUS, BOTTLE_NECK_RADIUS, BOTTLE_SHOULDER = 0.035, 0.015, 0.19  # the shoulder above the base
BOTTLE_BASE_HALF = (0.032, 0.032, 0.003)
BOTTLE_MASS = 0.25
BOTTLE_COLOR = (0.95, 0.55, 0.15)


def _bottle() -> RigidObject:
    h, r = BOTTLE_HEIGHT / 2, BOTTLE_RADIUS
    shoulder = BOTTLE_SHOULDER - h
    body_bottom = -h + 0.001
    inertia = (BOTTLE_MASS * (3 * r * r + BOTTLE_HEIGHT ** 2) / 12,) * 2 + (BOTTLE_MASS * r * r / 2,)
    return RigidObject("bottle", (
        _box("base", (0.0, 0.0, -h + BOTTLE_BASE_HALF[2]), BOTTLE_BASE_HALF, BOTTLE_COLOR),
        Shape("body", "cylinder", (r, shoulder - body_bottom), (0.0, 0.0, (shoulder + body_bottom) / 2),
              color=BOTTLE_COLOR),
        Shape("neck", "cylinder", (BOTTLE_NECK_RADIUS, h - shoulder), (0.0, 0.0, (h + shoulder) / 2),
              color=BOTTLE_COLOR),
    ), pos=(0.20, -0.25, h + 0.0005), mass=BOTTLE_MASS, inertia=inertia, friction=(1.0, 1.0, 0.0))


HANDOVER = Scene("handover", base="tabletop", objects=(_bottle(),))

# --- the framework demo: every kind of shape, a coacd mesh, an articulated fixture ----------------
# A 14 cm plastic bowl (12 hulls of at most 32 vertices) with a ball in it, a cabinet on the
# table's far side whose drawer slides out towards the robots, and a small static tote on the near
# side; every object is centred on the mirror plane. The hulls fill the bowl's floor about 4 mm
# higher than the mesh (coacd's concavity bound), hence the ball's drop. (A bottle standing on the
# cabinet was tried and left out: MuJoCo's cylinder-box contacts are not mirror-symmetric, and it
# drifted 1e-4 m from its mirror image within 20 steps.)
BOWL_WALL = 0.006
BOWL = MeshSpec(partial(half_bowl, radius=0.07, height=0.05, floor=0.035, wall=BOWL_WALL), hulls=12,
                max_hull_vertices=32, mirror_y=True)
CABINET_X = 0.27
CABINET_HALF = (0.1, 0.13, 0.08)  # outer half extents; the opening faces -x
PANEL = 0.01  # wall thickness
DRAWER_TRAVEL = 0.12


def _cabinet() -> ArticulatedObject:
    hx, hy, hz = CABINET_HALF
    t = PANEL / 2
    carcass = Link("carcass", (
        _box("bottom", (0.0, 0.0, t), (hx, hy, t), WOOD),
        _box("top", (0.0, 0.0, 2 * hz - t), (hx, hy, t), WOOD),
        _box("side_left", (0.0, hy - t, hz), (hx, t, hz - PANEL), WOOD),
        _box("side_right", (0.0, -(hy - t), hz), (hx, t, hz - PANEL), WOOD),
        _box("back", (hx - t, 0.0, hz), (t, hy - PANEL, hz - PANEL), WOOD),
    ), density=600.0)
    # The tray fits inside with 5 mm to spare; parent and child of a joint do not collide.
    depth, width, wall_h = hx - PANEL - 0.005, hy - PANEL - 0.005, 0.03
    floor_z = PANEL + 0.005 + t
    drawer = Link("drawer", (
        _box("floor", (-PANEL, 0.0, floor_z), (depth, width, t), TRAY),
        _box("front", (-(hx - t), 0.0, hz), (t, width, hz - PANEL - 0.005), TRAY),
        _box("back", (depth - PANEL - t, 0.0, floor_z + wall_h), (t, width, wall_h), TRAY),
        _box("side_left", (-PANEL, width - t, floor_z + wall_h), (depth, t, wall_h), TRAY),
        _box("side_right", (-PANEL, -(width - t), floor_z + wall_h), (depth, t, wall_h), TRAY),
        # Two round posts along x (a cylinder's z-axis turned onto x) carry a bar along y.
        Shape("post_left", "cylinder", (0.005, 0.025), (-hx - 0.0125, 0.035, hz + 0.01),
              (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0), STEEL),
        Shape("post_right", "cylinder", (0.005, 0.025), (-hx - 0.0125, -0.035, hz + 0.01),
              (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0), STEEL),
        Shape("handle", "capsule", (0.008, 0.08), (-hx - 0.025, 0.0, hz + 0.01),
              (math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0), STEEL),
    ), density=500.0)
    slide = Joint("slide", "prismatic", "carcass", "drawer", axis=(-1.0, 0.0, 0.0), limits=(0.0, DRAWER_TRAVEL),
                  stiffness=5.0, damping=2.0, friction=0.2)
    return ArticulatedObject("cabinet", (carcass, drawer), (slide,), pos=(CABINET_X, 0.0, 0.0))


BOWL_X, BOWL_Z = -0.02, 0.0005
BALL_RADIUS = 0.02
TOTE = (0.35, 0.35, 0.38)
FRAMEWORK_DEMO = Scene("framework_demo", base="tabletop", objects=(
    RigidObject("bowl", (Shape("hulls", "mesh", color=(0.3, 0.55, 0.8), mesh=BOWL),), pos=(BOWL_X, 0.0, BOWL_Z),
                mass=0.15, friction=(0.8, 0.8, 0.0)),
    RigidObject("ball", (Shape("collision", "sphere", (BALL_RADIUS,), color=(0.85, 0.2, 0.2)),),
                pos=(BOWL_X, 0.0, BOWL_Z + BOWL_WALL + BALL_RADIUS + 0.006), density=1100.0, friction=(0.9, 0.9, 0.0)),
    _cabinet(),
    Fixture("tote", (
        _box("floor", (0.0, 0.0, 0.0025), (0.045, 0.08, 0.0025), TOTE),
        _box("wall_left", (0.0, 0.0775, 0.025), (0.045, 0.0025, 0.025), TOTE),
        _box("wall_right", (0.0, -0.0775, 0.025), (0.045, 0.0025, 0.025), TOTE),
        _box("wall_far", (0.0425, 0.0, 0.025), (0.0025, 0.075, 0.025), TOTE),
        _box("wall_near", (-0.0425, 0.0, 0.025), (0.0025, 0.075, 0.025), TOTE),
    ), pos=(-0.2, 0.0, 0.0)),
), multiccd=True)

SCENES: dict[str, Scene] = {s.name: s for s in (TABLETOP, BOX_LIFT, TABLE_CLEAN, DRAWER_INSERT, THREADING, BOWL_STIR,
                                                HANDOVER, FOUR_ARM, FOUR_ARM_BOX, FRAMEWORK_DEMO)}
