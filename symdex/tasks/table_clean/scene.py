"""Table-clean's scene: the release's cubes (Isaac's 0.06 m DexCube at scale 1.2, 0.11 kg) on either
side and a tote between the hands: an open box of 0.16 x 0.24 x 0.12 m with 1 cm walls, its origin
at the bottom centre (tasks.md 1.1 estimates 0.14 x 0.20, weakly: two 0.072 m cubes then have 2 cm
to spare across it, less than a hand places a cube to). The tote is a free 5 kg body rather than
the release's kinematic one, so that a reset can move it in every world. Four-arm-box takes its
cubes from here."""

from __future__ import annotations

import numpy as np

from ...sim.scene_description import CLEARANCE, ORIGIN, RigidObject, Scene, Vec3, box, box_inertia

CUBE_HALF = 0.036
CUBE_MASS = 0.11
TOTE_OUTER = (0.08, 0.12, 0.06)  # half extents
TOTE_WALL = 0.01
TOTE_MASS = 5.0
# The tote's inside, wall to wall (x and y half extents), and its rim's height above its bottom.
TOTE_INNER_HALF = (TOTE_OUTER[0] - TOTE_WALL, TOTE_OUTER[1] - TOTE_WALL)
TOTE_RIM = 2 * TOTE_OUTER[2]
CUBE_COLOR, TOTE_COLOR = (0.85, 0.3, 0.25), (0.35, 0.55, 0.4)


def _tote() -> RigidObject:
    hx, hy, hz = TOTE_OUTER
    t = TOTE_WALL / 2
    return RigidObject("tote", (
        box("floor", (0.0, 0.0, t), (hx, hy, t), TOTE_COLOR),
        box("wall_far", (hx - t, 0.0, hz), (t, hy, hz), TOTE_COLOR),
        box("wall_near", (-(hx - t), 0.0, hz), (t, hy, hz), TOTE_COLOR),
        box("wall_left", (0.0, hy - t, hz), (hx - TOTE_WALL, t, hz), TOTE_COLOR),
        box("wall_right", (0.0, -(hy - t), hz), (hx - TOTE_WALL, t, hz), TOTE_COLOR),
    ), pos=(0.10, 0.0, CLEARANCE), mass=TOTE_MASS, friction=(1.0, 1.0, 0.0))


def cube(name: str, x: float, y: float) -> RigidObject:
    """A cube resting on the table at (x, y)."""
    half: Vec3 = (CUBE_HALF,) * 3
    return RigidObject(name, (box("collision", ORIGIN, half, CUBE_COLOR),), pos=(x, y, CUBE_HALF + CLEARANCE),
                       mass=CUBE_MASS, inertia=tuple(np.diag(box_inertia(CUBE_MASS, half))), friction=(1.0, 1.0, 0.0))


SCENE = Scene("table_clean", base="tabletop", objects=(cube("cube_a", 0.125, -0.35), cube("cube_b", 0.125, 0.35),
                                                       _tote()))
