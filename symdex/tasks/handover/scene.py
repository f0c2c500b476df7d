"""Handover's scene: tasks.md 5.1's stand-in for the release's orange bottle (an external asset):
0.24 m tall, a body of radius 0.035 m up to 0.19 m and a neck of radius 0.015 m above, its origin
at the centre and local z towards the cap. It stands on a thin square base plate, whose box-box
contacts with the table are exactly mirror-symmetric (a cylinder gets one contact on a box in MuJoCo
Warp, and a standing prism mesh, collided by GJK, rocked differently from its mirror image); the
body's cylinder ends a millimetre above the plate's underside. 0.25 kg (the middle of the paper's
[0.1, 0.4] kg range) with a solid cylinder's inertia about the origin."""

from __future__ import annotations

from ...sim.scene_description import CLEARANCE, RigidObject, Scene, Shape, box

BOTTLE_HEIGHT = 0.24
BOTTLE_RADIUS, BOTTLE_NECK_RADIUS, BOTTLE_SHOULDER = 0.035, 0.015, 0.19  # the shoulder above the base
BOTTLE_BASE_HALF = (0.032, 0.032, 0.003)
BOTTLE_MASS = 0.25
BOTTLE_COLOR = (0.95, 0.55, 0.15)
BOTTLE_START = (0.20, -0.25)  # x, y: in front of the right arm
BOTTLE_REST = BOTTLE_HEIGHT / 2 + CLEARANCE  # its centre above the table, standing


def _bottle() -> RigidObject:
    h, r = BOTTLE_HEIGHT / 2, BOTTLE_RADIUS
    shoulder = BOTTLE_SHOULDER - h
    body_bottom = -h + 0.001
    inertia = (BOTTLE_MASS * (3 * r * r + BOTTLE_HEIGHT ** 2) / 12,) * 2 + (BOTTLE_MASS * r * r / 2,)
    return RigidObject("bottle", (
        box("base", (0.0, 0.0, -h + BOTTLE_BASE_HALF[2]), BOTTLE_BASE_HALF, BOTTLE_COLOR),
        Shape("body", "cylinder", (r, shoulder - body_bottom), (0.0, 0.0, (shoulder + body_bottom) / 2),
              color=BOTTLE_COLOR),
        Shape("neck", "cylinder", (BOTTLE_NECK_RADIUS, h - shoulder), (0.0, 0.0, (h + shoulder) / 2),
              color=BOTTLE_COLOR),
    ), pos=(*BOTTLE_START, BOTTLE_REST), mass=BOTTLE_MASS, inertia=inertia, friction=(1.0, 1.0, 0.0))


SCENE = Scene("handover", base="tabletop", objects=(_bottle(),))
