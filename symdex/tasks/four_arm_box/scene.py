"""Four-arm-box's scene, on the four-arm table. tasks.md section 6 gives no sizes; ours: a cardboard
box of 0.24 x 0.24 x 0.14 m (1 cm walls, open top, 4 kg: heavy enough that the flap arms' pushes do
not slide it) at the table's centre, with two 6 mm flaps of 0.235 x 0.118 m hinged along x at the
top of its -y and +y walls. Closed (q = 0) they lie on the rim and meet over the middle with 4 mm to
spare; they open outward up to 1.9 rad (109 degrees, leaning over their wall towards the flap arm),
where a constant opening torque (the task's) holds them. Flap b is flap a turned half a turn about
the box's z-axis, so the box is its own image under two quarter turns and a quarter turn hands the
flaps to the other pair of arms. Two of table-clean's 0.072 m cubes start between the box and the
picking arms, each the other's image under the half turn: carried straight in, they pass between
the open flaps. The task places everything per world."""

from __future__ import annotations

from ...sim.scene_description import CLEARANCE, IDENTITY, ArticulatedObject, Joint, Link, Scene, box
from ..table_clean.scene import cube

CARDBOARD = (0.76, 0.6, 0.4)
FOUR_ARM_BOX_OUTER = (0.12, 0.12, 0.14)  # half x, half y, full height
FOUR_ARM_BOX_WALL = 0.01
FOUR_ARM_BOX_MASS = 4.0
BOX_INNER_HALF = FOUR_ARM_BOX_OUTER[0] - FOUR_ARM_BOX_WALL  # wall to wall, along x and y alike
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
    return Link(name, (box("board", (0.0, FLAP_LENGTH / 2, FLAP_THICKNESS / 2),
                           (FLAP_HALF_WIDTH, FLAP_LENGTH / 2, FLAP_THICKNESS / 2), CARDBOARD),),
                pos=(0.0, side * hy, h), rot=IDENTITY if side < 0 else (0.0, 0.0, 0.0, 1.0), mass=FLAP_MASS)


def _flap_box() -> ArticulatedObject:
    hx, hy, h = FOUR_ARM_BOX_OUTER
    t = FOUR_ARM_BOX_WALL / 2
    carcass = Link("carcass", (
        box("floor", (0.0, 0.0, t), (hx, hy, t), CARDBOARD),
        box("wall_nx", (-(hx - t), 0.0, h / 2), (t, hy - FOUR_ARM_BOX_WALL, h / 2), CARDBOARD),
        box("wall_px", (hx - t, 0.0, h / 2), (t, hy - FOUR_ARM_BOX_WALL, h / 2), CARDBOARD),
        box("wall_ny", (0.0, -(hy - t), h / 2), (hx, t, h / 2), CARDBOARD),
        box("wall_py", (0.0, hy - t, h / 2), (hx, t, h / 2), CARDBOARD),
    ), mass=FOUR_ARM_BOX_MASS)
    hinges = tuple(Joint(f"hinge_{name}", "revolute", "carcass", f"flap_{name}", axis=(-side, 0.0, 0.0),
                         limits=(0.0, FLAP_OPEN), anchor=(0.0, side * hy, h), damping=0.02, armature=0.001,
                         limit_timeconst=0.02)
                   for name, side in (("a", -1.0), ("b", 1.0)))
    return ArticulatedObject("box", (carcass, _flap("flap_a", -1.0), _flap("flap_b", 1.0)), hinges,
                             pos=(0.0, 0.0, CLEARANCE), fixed=False, friction=(1.0, 1.0, 0.0))


SCENE = Scene("four_arm_box", base="four_arm_table", objects=(
    cube("cube_a", *FOUR_ARM_CUBE), cube("cube_b", -FOUR_ARM_CUBE[0], -FOUR_ARM_CUBE[1]), _flap_box()))
