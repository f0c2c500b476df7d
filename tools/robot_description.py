"""The UF850 + Allegro V4 robot as numbers, and its exact mirror image.

Everything is expressed in the robot's base frame at the zero joint configuration: body poses,
collision primitives, inertial properties and joint anchors/axes in that frame. The authoring tool
turns this into USD; keeping a world-frame description makes the mirror a one-line map
(p -> M p, R -> M R m) instead of a re-derivation of every local offset.

Sources (numbers only): UFACTORY 850 modified D-H parameters, link masses and centres of mass
(vendor kinematic/dynamic parameter sheet); Allegro Hand V4 link offsets, joint axes and limits,
collision box sizes (public right-hand description); Allegro link masses (vendor description).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from symdex.sim.scene_description import box_inertia

MIRROR = np.diag([1.0, -1.0, 1.0])  # reflection through the base frame's xz-plane (y -> -y)
LOCAL_MIRROR = np.diag([1.0, -1.0, 1.0])  # the hand's own mirror (its local y -> -y)

# PD gains per joint from the release (N m / rad and N m s / rad).
ARM_GAINS = (2000.0, 16.0)
HAND_LEVEL_GAINS = {1: (325.0, 20.0), 2: (425.0, 25.0), 3: (245.0, 15.0), 4: (1050.0, 65.0)}
THUMB_GAINS = {1: (100.0, 5.0), 2: (300.0, 15.0), 3: (1270.0, 100.0), 4: (1000.0, 50.0)}
# Reflected rotor inertia of the geared servos. It also keeps the stiff finger PD stable at the
# 1/120 s step: an explicit spring needs dt < 2 sqrt(I / k), i.e. I > 0.022 for the thumb's 1270.
ARM_ARMATURE = 0.1
HAND_ARMATURE = 0.03

ARM_COLOR = (0.85, 0.85, 0.87)
HAND_COLOR = (0.15, 0.15, 0.17)
TIP_COLOR = (0.92, 0.92, 0.92)


@dataclass(frozen=True)
class Shape:
    """A collision primitive in its body's local frame. Boxes take half extents, capsules a
    radius and the length of their cylindrical part along the local z-axis."""

    name: str
    kind: str  # "box" | "capsule" | "sphere"
    pos: np.ndarray
    rot: np.ndarray
    size: tuple[float, ...]
    color: tuple[float, float, float]


@dataclass(frozen=True)
class Body:
    name: str
    pos: np.ndarray  # base-frame position at q = 0
    rot: np.ndarray  # base-frame orientation (3x3) at q = 0
    mass: float
    com: np.ndarray  # local
    inertia: np.ndarray  # local 3x3 about the centre of mass
    shapes: tuple[Shape, ...]
    part: str  # "arm" | "hand"


@dataclass(frozen=True)
class Joint:
    name: str
    parent: str
    child: str
    anchor: np.ndarray  # base frame
    axis: np.ndarray  # base frame, unit
    lower: float  # rad
    upper: float
    stiffness: float
    damping: float
    armature: float
    # How the mirrored robot's axis is chosen: "local" keeps the same local axis vector in the
    # mirrored body frame (the vendor's convention for the arm and the finger abduction joints),
    # "mirrored" takes the reflected axial vector so that positive motion mirrors positive motion.
    mirror_axis: str


@dataclass(frozen=True)
class Robot:
    name: str
    bodies: tuple[Body, ...]
    joints: tuple[Joint, ...]  # canonical order: arm joint1..6, then the hand finger by finger
    default_q: tuple[float, ...]
    palm_body: str
    fingertip_bodies: tuple[str, ...]
    extra: dict = field(default_factory=dict)

    def body(self, name: str) -> Body:
        return next(b for b in self.bodies if b.name == name)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _quat_wxyz_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rotation_z_to(direction: np.ndarray) -> np.ndarray:
    """A rotation taking the local z-axis onto ``direction`` (for capsules)."""
    d = direction / np.linalg.norm(direction)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, d)
    c = float(np.dot(z, d))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


def _rod_inertia(mass: float, radius: float, length: float) -> np.ndarray:
    """Solid cylinder of the capsule's overall length along local z."""
    l = length + 2 * radius
    t = mass * (3 * radius * radius + l * l) / 12
    return np.diag([t, t, mass * radius * radius / 2])


def _capsule(name: str, p0: np.ndarray, p1: np.ndarray, radius: float, color) -> Shape:
    return Shape(name, "capsule", (p0 + p1) / 2, _rotation_z_to(p1 - p0), (radius, float(np.linalg.norm(p1 - p0))), color)


# --- UF850 -----------------------------------------------------------------------------------
# Modified D-H rows (theta offset deg, d m, alpha deg, a m): T_i = Rx(alpha) Tx(a) Rz(theta) Tz(d).
UF850_MDH = ((0.0, 0.364, 0.0, 0.0), (90.0, 0.0, 90.0, 0.0), (90.0, 0.0, 180.0, 0.390),
             (0.0, 0.426, -90.0, 0.150), (0.0, 0.0, -90.0, 0.0), (0.0, 0.090, 90.0, 0.0))
UF850_LIMITS = ((-2 * math.pi, 2 * math.pi), (-2.3038, 2.3038), (-4.2237, 0.0611),
                (-2 * math.pi, 2 * math.pi), (-2.1642, 2.1642), (-2 * math.pi, 2 * math.pi))
UF850_MASS = (4.811, 3.166, 2.247, 2.12, 1.346, 0.225)
UF850_COM_MM = ((-0.049, 13.92, -20.31), (327.98, 0.074, 6.48), (130.23, 105.18, 8.97),
                (0.016, -38.47, -98.3), (-0.42, -17.6, -1.42), (0.15, 1.38, -13.97))
UF850_BASE_MASS = 2.7  # the fixed base does not move; its mass only matters for display
UF850_DEFAULT_Q = (0.05, 0.0, -0.5, 1.4, -1.0, -3.14)


def _uf850_frames() -> list[np.ndarray]:
    frames, t = [], np.eye(4)
    for off, d, alpha, a in UF850_MDH:
        step = np.eye(4)
        step[:3, :3] = _rot_x(math.radians(alpha)) @ _rot_z(math.radians(off))
        step[:3, 3] = _rot_x(math.radians(alpha)) @ np.array([a, 0.0, 0.0]) + step[:3, :3] @ np.array([0, 0, d])
        t = t @ step
        frames.append(t.copy())
    return frames


def _symmetric_com(rot: np.ndarray, com: np.ndarray) -> np.ndarray:
    """Project a centre of mass onto the arm's plane of symmetry (in link coordinates).

    The vendor's centres of mass sit up to 0.1 m off the plane the arm spans at q = 0; kept as
    they are, the left arm could not be the mirror image of the right one. The masses are kept.
    """
    m_local = rot.T @ MIRROR @ rot
    return 0.5 * (com + m_local @ com)


def uf850_arm(prefix: str) -> tuple[list[Body], list[Joint]]:
    frames = _uf850_frames()
    radii = (0.075, 0.065, 0.06, 0.055, 0.05, 0.045, 0.04)
    base = Body(
        f"{prefix}link_base", np.zeros(3), np.eye(3), UF850_BASE_MASS, np.array([0.0, 0.0, 0.1]),
        _rod_inertia(UF850_BASE_MASS, radii[0], 0.2),
        (_capsule("collision", np.array([0, 0, radii[0]]), np.array([0, 0, 0.30]), radii[0], ARM_COLOR),), "arm")
    # Collision segments of each link between points given in the link's own frame.
    segments = {
        1: (np.array([0, 0, -0.05]), np.array([0, 0, 0.0])),
        2: (np.array([0.0, 0, 0]), np.array([0.39, 0, 0])),
        3: (np.array([0.0, 0, 0]), np.array([0.15, 0, 0])),
        4: (np.array([0, 0, -0.40]), np.array([0, 0, -0.06])),
        5: (np.array([0, 0, -0.03]), np.array([0, 0, 0.03])),
        # The flange is link 6's origin: the capsule's cap ends on its face instead of reaching 4 cm
        # past it, along the palm, where it stood 2.9 cm proud of the palm's grasping face. (The
        # inertia, taken from the capsule, shrank by a quarter: negligible beside the hand's.)
        6: (np.array([0, 0, -0.05]), np.array([0, 0, -0.04])),
    }
    bodies, joints = [base], []
    parent = base.name
    for i, frame in enumerate(frames, start=1):
        rot, pos = frame[:3, :3], frame[:3, 3]
        p0, p1 = segments[i]
        shape = _capsule("collision", p0, p1, radii[i], ARM_COLOR)
        mass = UF850_MASS[i - 1]
        inertia = shape.rot @ _rod_inertia(mass, radii[i], float(np.linalg.norm(p1 - p0))) @ shape.rot.T
        com = _symmetric_com(rot, np.array(UF850_COM_MM[i - 1]) / 1000.0)
        name = f"{prefix}link{i}"
        bodies.append(Body(name, pos, rot, mass, com, inertia, (shape,), "arm"))
        lo, hi = UF850_LIMITS[i - 1]
        joints.append(Joint(f"{prefix}joint{i}", parent, name, pos, rot[:, 2], lo, hi,
                            *ARM_GAINS, ARM_ARMATURE, "local"))
        parent = name
    return bodies, joints


# --- Allegro V4 (right hand), palm frame: fingers along +z, flexing towards +x (the grasping side)
FINGERS = ("if", "mf", "pf")  # index, middle, ring ("pf" in the release's naming)
FINGER_BASE = {
    "if": (np.array([0.0, 0.0435, -0.001542]), _quat_wxyz_to_matrix(0.999048, -0.0436194, 0.0, 0.0)),
    "mf": (np.array([0.0, 0.0, 0.0007]), np.eye(3)),
    "pf": (np.array([0.0, -0.0435, -0.001542]), _quat_wxyz_to_matrix(0.999048, 0.0436194, 0.0, 0.0)),
}
FINGER_OFFSETS = (0.0164, 0.054, 0.0384)  # base->proximal, proximal->medial, medial->distal along z
FINGER_LIMITS = ((-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618))
FINGER_BOXES = (((0.0098, 0.01375, 0.0082), 0.0082), ((0.0098, 0.01375, 0.027), 0.027),
                ((0.0098, 0.01375, 0.0192), 0.0192), ((0.0098, 0.01375, 0.008), 0.008))
FINGER_MASS = (0.0119, 0.065, 0.0355, 0.0264)  # distal includes its tip
FINGERTIP = (0.012, 0.01, 0.019)  # capsule radius, length, z offset on the distal link
THUMB_BASE = (np.array([-0.0182, 0.019333, -0.045987]), _quat_wxyz_to_matrix(0.477714, -0.521334, -0.521334, -0.477714))
THUMB_OFFSETS = (np.array([-0.027, 0.005, 0.0399]), np.array([0, 0, 0.0177]), np.array([0, 0, 0.0514]))
THUMB_AXES = (np.array([-1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), np.array([0, 1.0, 0]))
THUMB_LIMITS = ((0.263, 1.396), (-0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719))
THUMB_BOXES = (((0.0179, 0.017, 0.02275), np.array([-0.0179, 0.009, 0.0145])),
               ((0.0098, 0.01375, 0.00885), np.array([0, 0, 0.00885])),
               ((0.0098, 0.01375, 0.0257), np.array([0, 0, 0.0257])),
               ((0.0098, 0.01375, 0.0157), np.array([0, 0, 0.0157])))
THUMB_MASS = (0.0176, 0.0119, 0.038, 0.0556)
THUMBTIP = (0.012, 0.008, 0.035)
PALM_BOX = ((0.0204, 0.0565, 0.0475), np.array([-0.0093, 0.0, -0.0475]))
PALM_MASS = 0.4154
MOUNT_GAP = 0.01  # adapter between the arm's flange and the hand's wrist plate


def allegro_hand(prefix: str, palm_pose: tuple[np.ndarray, np.ndarray], parent: str) -> tuple[list[Body], list[Joint]]:
    """The right hand, its palm at ``palm_pose`` (base frame), fixed to ``parent``."""
    palm_pos, palm_rot = palm_pose

    def to_base(pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return palm_pos + palm_rot @ pos, palm_rot @ rot

    half, center = PALM_BOX
    palm = Body(f"{prefix}palm_link", palm_pos, palm_rot, PALM_MASS, center, box_inertia(PALM_MASS, half),
                (Shape("collision", "box", center, np.eye(3), half, HAND_COLOR),), "hand")
    bodies = [palm]
    joints: list[Joint] = []

    def add_link(name: str, pos: np.ndarray, rot: np.ndarray, mass: float, box, box_center, tip=None) -> Body:
        shapes = [Shape("collision", "box", box_center, np.eye(3), box, HAND_COLOR)]
        inertia = box_inertia(mass, box)
        if tip is not None:
            radius, length, z = tip
            shapes.append(Shape("tip", "capsule", np.array([0, 0, z]), np.eye(3), (radius, length), TIP_COLOR))
        body = Body(name, pos, rot, mass, box_center, inertia, tuple(shapes), "hand")
        bodies.append(body)
        return body

    for finger in FINGERS:
        pos, rot = to_base(*FINGER_BASE[finger])
        parent_name = palm.name
        for level in range(1, 5):
            half_box, zc = FINGER_BOXES[level - 1]
            tip = FINGERTIP if level == 4 else None
            body = add_link(f"{prefix}{finger}{level}", pos, rot, FINGER_MASS[level - 1], half_box,
                            np.array([0, 0, zc]), tip)
            axis = rot @ (np.array([0, 0, 1.0]) if level == 1 else np.array([0, 1.0, 0]))
            lo, hi = FINGER_LIMITS[level - 1]
            joints.append(Joint(f"{prefix}j{finger}{level}", parent_name, body.name, pos, axis, lo, hi,
                                         *HAND_LEVEL_GAINS[level], HAND_ARMATURE,
                                         "local" if level == 1 else "mirrored"))
            parent_name = body.name
            if level < 4:
                pos = pos + rot @ np.array([0, 0, FINGER_OFFSETS[level - 1]])
    pos, rot = to_base(*THUMB_BASE)
    parent_name = palm.name
    for level in range(1, 5):
        half_box, center = THUMB_BOXES[level - 1]
        tip = THUMBTIP if level == 4 else None
        body = add_link(f"{prefix}th{level}", pos, rot, THUMB_MASS[level - 1], half_box, center, tip)
        lo, hi = THUMB_LIMITS[level - 1]
        joints.append(Joint(f"{prefix}jth{level}", parent_name, body.name, pos, rot @ THUMB_AXES[level - 1],
                                     lo, hi, *THUMB_GAINS[level], HAND_ARMATURE, "mirrored"))
        parent_name = body.name
        if level < 4:
            pos = pos + rot @ THUMB_OFFSETS[level - 1]
    return bodies, joints


def _palm_pose(flange: Body) -> tuple[np.ndarray, np.ndarray]:
    """Palm on the flange: fingers continue the flange's z-axis and the palm's grasping side (+x of
    the palm) is the flange's -y. At the release's default pose the fingers then point to the
    robot's centre line, and the grasping sides face back towards the robots and down."""
    rot = flange.rot @ _rot_z(-math.pi / 2)
    depth = MOUNT_GAP + 2 * PALM_BOX[0][2]
    return flange.pos + flange.rot @ np.array([0, 0, depth]), rot


def right_robot() -> Robot:
    prefix = "right_"
    arm_bodies, arm_joints = uf850_arm(prefix)
    flange = arm_bodies[-1]
    hand_bodies, hand_joints = allegro_hand(prefix, _palm_pose(flange), flange.name)
    bodies = tuple(arm_bodies + hand_bodies)
    joints = tuple(arm_joints + hand_joints)
    # The hand opens flat: zero where the range allows, else the nearest limit (thumb rotation).
    default = UF850_DEFAULT_Q + tuple(min(max(0.0, j.lower), j.upper) for j in hand_joints)
    tips = tuple(f"{prefix}{f}4" for f in FINGERS) + (f"{prefix}th4",)
    return Robot("uf850_allegro_right", bodies, joints, default, f"{prefix}palm_link", tips,
                 {"mount_parent": flange.name})


def _mirror_local(body: Body) -> np.ndarray:
    """The reflection m, in the body's own coordinates, with mirrored orientation M R m.

    For arm links, whose frames lie in the arm's plane of symmetry at q = 0, m = R^T M R keeps the
    vendor's frame (the mirrored arm is the same arm). Hand links use the hand's own mirror.
    """
    if body.part == "arm":
        m = body.rot.T @ MIRROR @ body.rot
        if not np.allclose(np.abs(m), np.eye(3), atol=1e-9):
            raise ValueError(f"{body.name}: frame is not aligned with the plane of symmetry")
        return np.round(m)
    return LOCAL_MIRROR


def mirrored(robot: Robot, name: str, side_from: str, side_to: str) -> Robot:
    """The mirror image of ``robot`` through its base xz-plane, renamed ``side_from`` -> ``side_to``."""

    def rename(s: str) -> str:
        return s.replace(side_from, side_to, 1)

    local = {b.name: _mirror_local(b) for b in robot.bodies}
    bodies = []
    for b in robot.bodies:
        m = local[b.name]
        shapes = tuple(replace(s, pos=m @ s.pos, rot=m @ s.rot @ LOCAL_MIRROR) for s in b.shapes)
        bodies.append(replace(b, name=rename(b.name), pos=MIRROR @ b.pos, rot=MIRROR @ b.rot @ m,
                              com=m @ b.com, inertia=m @ b.inertia @ m, shapes=shapes))
    joints = []
    for j in robot.joints:
        child = robot.body(j.child)
        if j.mirror_axis == "local":
            axis = MIRROR @ child.rot @ local[child.name] @ (child.rot.T @ j.axis)
        else:
            axis = -(MIRROR @ j.axis)
        # The motion that mirrors +theta on the source is +theta about -M a; a sign flip reverses limits.
        sign = float(np.dot(axis, -(MIRROR @ j.axis)))
        lo, hi = (j.lower, j.upper) if sign > 0 else (-j.upper, -j.lower)
        joints.append(replace(j, name=rename(j.name), parent=rename(j.parent), child=rename(j.child),
                              anchor=MIRROR @ j.anchor, axis=axis, lower=lo, upper=hi))
    default = tuple(
        q * float(np.dot(jl.axis, -(MIRROR @ jr.axis))) for q, jl, jr in zip(robot.default_q, joints, robot.joints)
    )
    return Robot(name, tuple(bodies), tuple(joints), default, rename(robot.palm_body),
                 tuple(rename(t) for t in robot.fingertip_bodies),
                 {k: rename(v) for k, v in robot.extra.items()})


def left_robot() -> Robot:
    return mirrored(right_robot(), "uf850_allegro_left", "right_", "left_")
