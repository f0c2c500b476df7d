"""Threading's scene: tasks.md 3.1's stand-ins (the release's meshes are external). A 0.09 m cube with
a 0.03 m square hole along its local z, of four boxes, 0.2 kg; and a drill of boxes with a pin on
its chuck, its frame x towards the back, the bit towards -x, z up, origin at the body's centre,
0.5 kg. Both are mirror-symmetric about their local xz-planes (a real drill is only nearly so)."""

from __future__ import annotations

import math

from ...sim.scene_description import CLEARANCE, RigidObject, Scene, Shape, box

HOLED_HALF = 0.045
HOLE_HALF = 0.015
CUBE_REST = HOLED_HALF + CLEARANCE  # the cube's centre above the table, lying on its side
# The drill's parts in its frame (centre, half extents); it stands on its battery.
BATTERY, BATTERY_HALF = (0.025, 0.0, -0.045), (0.055, 0.03, 0.015)
HOUSING, HOUSING_HALF = (-0.01, 0.0, 0.07), (0.08, 0.025, 0.03)
CHUCK, CHUCK_HALF = (-0.105, 0.0, 0.07), (0.015, 0.015, 0.015)
PIN_RADIUS, PIN_LENGTH = 0.006, 0.03  # along -x from the chuck's front, its rounded ends included
_CHUCK_FRONT = CHUCK[0] - CHUCK_HALF[0]
PIN_CENTRE = (_CHUCK_FRONT - PIN_LENGTH / 2, 0.0, CHUCK[2])
PIN_TIP = (_CHUCK_FRONT - PIN_LENGTH, 0.0, CHUCK[2])
DRILL_REST = -(BATTERY[2] - BATTERY_HALF[2]) + CLEARANCE  # the drill's origin above the table, standing
DRILL_MASS = 0.5
METAL, PLASTIC = (0.55, 0.55, 0.6), (0.2, 0.45, 0.8)


def _holed_cube() -> RigidObject:
    a, b = HOLED_HALF, HOLE_HALF
    slab, post = ((a - b) / 2, a, a), (b, (a - b) / 2, a)
    centre = (a + b) / 2
    return RigidObject("holed_cube", (
        box("wall_px", (centre, 0.0, 0.0), slab, PLASTIC),
        box("wall_nx", (-centre, 0.0, 0.0), slab, PLASTIC),
        box("wall_py", (0.0, centre, 0.0), post, PLASTIC),
        box("wall_ny", (0.0, -centre, 0.0), post, PLASTIC),
    ), pos=(0.10, -0.30, CUBE_REST), rot=(math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0), mass=0.2,
        friction=(1.0, 1.0, 0.0))


def _drill() -> RigidObject:
    return RigidObject("drill", (
        box("battery", BATTERY, BATTERY_HALF, PLASTIC),
        box("handle", (0.04, 0.0, 0.0), (0.0175, 0.015, 0.035), PLASTIC),
        box("housing", HOUSING, HOUSING_HALF, PLASTIC),
        box("chuck", CHUCK, CHUCK_HALF, METAL),
        # A capsule's axis is its local z, turned onto x.
        Shape("pin", "capsule", (PIN_RADIUS, PIN_LENGTH - 2 * PIN_RADIUS), PIN_CENTRE,
              (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0), METAL),
    ), pos=(0.15, 0.20, DRILL_REST), rot=(math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)), mass=DRILL_MASS,
        friction=(1.0, 1.0, 0.0))


SCENE = Scene("threading", base="tabletop", objects=(_holed_cube(), _drill()))
