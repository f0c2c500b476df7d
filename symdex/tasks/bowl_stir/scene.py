"""Bowl-stir's scene: tasks.md 4.1's stand-ins (the release's bowl and rotary egg-beater are external
meshes; a rotary beater is chiral, so a whisk takes its place). The bowl is boxes, not coacd hulls: an 18 mm floor
box and 16 flared 8 mm wall boxes from 0.08 m at the floor to 0.115 m at the 0.08 m rim, 1.0 kg,
its origin at the bottom centre; the walls stop 16 mm above the table, so only the floor's four
corners touch it (the floor's corners reach past the walls' foot on the diagonals). Boxes collide
with spheres and boxes on MuJoCo's cheap primitive paths and keep the three 0.03 m balls in (a
44-hull mesh bowl cost twice as much per step and held ~34 contacts at rest, tasks.md 9.3). The
whisk's frame has +z from its head to its handle, its origin on the axis 0.24 m above the head's tip:
a 0.18 m handle capsule of radius 0.012 ending in a 0.024 m knob, and a head of four 0.05 x 0.12 m
blades through its axis, 45 degrees apart (so it is its own image under either mirror), 0.25 kg."""

from __future__ import annotations

import math

from ...sim.scene_description import CLEARANCE, STEEL, RigidObject, Scene, Shape, box, quat_mul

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
BOWL_REST = CLEARANCE  # the bowl's origin (its bottom) above the table
# Lying on its side, the whisk's axis is a knob's radius above the table (its blades touch it too).
WHISK_REST = WHISK_KNOB


def _stir_bowl() -> RigidObject:
    slope = math.atan2(BOWL_RIM - BOWL_FOOT, BOWL_DEPTH - BOWL_FLOOR)
    t = BOWL_WALL_THICKNESS / 2
    overlap = 0.001  # the walls reach this far into the floor along their slope: no seam for a ball
    length = math.hypot(BOWL_RIM - BOWL_FOOT, BOWL_DEPTH - BOWL_FLOOR) + overlap
    # The inner face's midpoint, then out by half the thickness along the wall's normal.
    r_mid = 0.5 * (BOWL_RIM + BOWL_FOOT) - 0.5 * overlap * math.sin(slope) + t * math.cos(slope)
    z_mid = 0.5 * (BOWL_DEPTH + BOWL_FLOOR) - 0.5 * overlap * math.cos(slope) - t * math.sin(slope)
    half_width = 1.05 * (BOWL_RIM + BOWL_WALL_THICKNESS) * math.tan(math.pi / BOWL_WALLS)  # overlapping at the rim
    shapes = [box("floor", (0.0, 0.0, BOWL_FLOOR / 2), (BOWL_FOOT, BOWL_FOOT, BOWL_FLOOR / 2), CERAMIC)]
    for i in range(BOWL_WALLS):
        phi = 2 * math.pi * i / BOWL_WALLS
        # Turned to face the axis (yaw phi), then tilted outward by the slope (about its local y).
        yaw = (math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2))
        tilt = (math.cos(slope / 2), 0.0, math.sin(slope / 2), 0.0)
        rot = quat_mul(yaw, tilt)
        shapes.append(Shape(f"wall{i:02d}", "box", (t, half_width, length / 2),
                            (r_mid * math.cos(phi), r_mid * math.sin(phi), z_mid), rot, CERAMIC))
    return RigidObject("bowl", tuple(shapes), pos=(BOWL_STIR_X, 0.0, BOWL_REST), mass=BOWL_MASS,
                       friction=(0.8, 0.8, 0.0))


def _stir_ball(name: str, angle: float) -> RigidObject:
    a = math.radians(angle)
    return RigidObject(name, (Shape("collision", "sphere", (STIR_BALL_RADIUS,), color=(0.8, 0.15, 0.2)),),
                       pos=(BOWL_STIR_X + STIR_BALL_RING * math.cos(a), STIR_BALL_RING * math.sin(a),
                            BOWL_REST + BOWL_FLOOR + STIR_BALL_RADIUS + CLEARANCE),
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


SCENE = Scene("bowl_stir", base="tabletop", objects=(
    _stir_bowl(), _whisk(), *(_stir_ball(f"ball{i}", 120.0 * i) for i in range(3)),
))
