"""Box-lift's scene: a cardboard tote of 0.2 x 0.3 x 0.15 m, 0.3 kg (the middle of the release's
[0.1, 0.5] kg mass randomisation), long side between the hands; friction at the middle of the
[0.24, 1.6] range."""

from __future__ import annotations

import numpy as np

from ...sim.scene_description import ORIGIN, RigidObject, Scene, box, box_inertia

BOX_HALF = (0.1, 0.15, 0.075)
BOX_MASS = 0.3
SCENE = Scene("box_lift", base="tabletop", objects=(
    RigidObject("box", (box("collision", ORIGIN, BOX_HALF, (0.75, 0.55, 0.25)),), pos=(0.1, 0.0, BOX_HALF[2]),
                mass=BOX_MASS, inertia=tuple(np.diag(box_inertia(BOX_MASS, BOX_HALF))), friction=(0.92, 0.92, 0.0)),
))
