"""Drawer-insert's scene: tasks.md 2.1's stand-ins (the release's toy dog and drawer are external
assets). A toy of two boxes, mirror-symmetric about its own xz-plane (0.11 kg), and a cabinet of
1 cm boards, open at its front (local +x; the cabinet is turned 180 degrees to face the arms), its
origin at its centre, with a tray that slides out along local +x (0 closed to 0.25 m open) and a bar
handle 5 cm proud of its centred front panel, 0.16 m wide: the 4 cm behind the bar and 0.12 m
between its posts take an Allegro hand's curled fingertips (2.4 cm across, the index to ring span
9 cm), which the reference's 0.10 m bar 3 cm proud would not. The slide has no spring: a drawer
that closes itself (the release's 10 N/m drive to 0) leaves nothing for the closing arm to do; 2 N
of dry friction keeps it where a hand leaves it."""

from __future__ import annotations

from ...sim.scene_description import (CLEARANCE, ORIGIN, STEEL, TRAY, WOOD, ArticulatedObject, Joint, Link,
                                      RigidObject, Scene, box)

TOY_COLOR = (0.9, 0.75, 0.2)
TOY_BODY_HALF = (0.045, 0.0225, 0.02)
TOY_REST = TOY_BODY_HALF[2] + CLEARANCE  # the toy's centre above the table, at rest
CABINET_OUTER = (0.15, 0.15, 0.10)  # half extents: 0.30 x 0.30 x 0.20 m
CABINET_POSITION = (0.40, 0.10, CABINET_OUTER[2])  # the release's, for the right arm placing the toy; on the table
CABINET_ROT = (0.0, 0.0, 0.0, 1.0)  # turned 180 degrees, its opening towards the arms
DRAWER_TRAVEL = 0.25
BOARD = 0.01
HANDLE_PROUD = 0.05
HANDLE_HALF_WIDTH = 0.08
TRAY_MASS = 0.5
# The tray: 0.27 x 0.27 x 0.12 m inside the carcass with 5 mm to spare (half depth, half width, wall
# height), its front panel 0.30 x 0.18.
TRAY_HALF, TRAY_WALL = (0.135, 0.135), 0.06
_TRAY_FLOOR_Z, _TRAY_X = -CABINET_OUTER[2] + BOARD + 0.005 + BOARD / 2, CABINET_OUTER[0] - TRAY_HALF[0]
HANDLE_OFFSET = (CABINET_OUTER[0] + HANDLE_PROUD, 0.0, 0.0)  # the handle bar's centre in the tray's frame
# The tray's inside, from its floor to its rim and wall to wall, in its frame (centre, half extents).
TRAY_INSIDE = (((_TRAY_X - TRAY_HALF[0] + CABINET_OUTER[0]) / 2, 0.0, _TRAY_FLOOR_Z + BOARD / 4 + TRAY_WALL),
               ((CABINET_OUTER[0] - BOARD - (_TRAY_X - TRAY_HALF[0] + BOARD)) / 2, TRAY_HALF[1] - BOARD,
                TRAY_WALL - BOARD / 4))


def _toy() -> RigidObject:
    return RigidObject("toy", (
        box("body", ORIGIN, TOY_BODY_HALF, TOY_COLOR),
        box("head", (0.0325, 0.0, 0.0325), (0.0225, 0.0225, 0.0225), TOY_COLOR),
    ), pos=(0.05, -0.35, TOY_REST), mass=0.11, friction=(1.0, 1.0, 0.0))


def _drawer_cabinet() -> ArticulatedObject:
    hx, hy, hz = CABINET_OUTER
    t = BOARD / 2
    carcass = Link("carcass", (
        box("bottom", (0.0, 0.0, -hz + t), (hx, hy, t), WOOD),
        box("top", (0.0, 0.0, hz - t), (hx, hy, t), WOOD),
        box("side_left", (0.0, hy - t, 0.0), (hx, t, hz - BOARD), WOOD),
        box("side_right", (0.0, -(hy - t), 0.0), (hx, t, hz - BOARD), WOOD),
        box("back", (-(hx - t), 0.0, 0.0), (t, hy - BOARD, hz - BOARD), WOOD),
    ), density=600.0)
    (depth, width), wall = TRAY_HALF, TRAY_WALL
    floor_z, centre_x = _TRAY_FLOOR_Z, _TRAY_X
    tray = Link("tray", (
        box("floor", (centre_x, 0.0, floor_z), (depth, width, t), TRAY),
        box("back", (centre_x - depth + t, 0.0, floor_z + wall), (t, width, wall), TRAY),
        box("side_left", (centre_x, width - t, floor_z + wall), (depth, t, wall), TRAY),
        box("side_right", (centre_x, -(width - t), floor_z + wall), (depth, t, wall), TRAY),
        box("front", (hx - t, 0.0, 0.0), (t, hy, 0.09), TRAY),
        box("handle", HANDLE_OFFSET, (0.01, HANDLE_HALF_WIDTH, 0.01), STEEL),
        box("handle_left", (hx + HANDLE_PROUD / 2, HANDLE_HALF_WIDTH - 0.01, 0.0), (HANDLE_PROUD / 2, 0.01, 0.01),
            STEEL),
        box("handle_right", (hx + HANDLE_PROUD / 2, -(HANDLE_HALF_WIDTH - 0.01), 0.0),
            (HANDLE_PROUD / 2, 0.01, 0.01), STEEL),
    ), mass=TRAY_MASS)
    slide = Joint("slide", "prismatic", "carcass", "tray", axis=(1.0, 0.0, 0.0), limits=(0.0, DRAWER_TRAVEL),
                  damping=1.0, friction=2.0)
    return ArticulatedObject("cabinet", (carcass, tray), (slide,), pos=CABINET_POSITION, rot=CABINET_ROT)


SCENE = Scene("drawer_insert", base="tabletop", objects=(_toy(), _drawer_cabinet()))
