"""Where each world of a symmetric rollout is drawn, and the markers that make the symmetry visible.

All worlds are simulated at the origin. World g is drawn shifted by Q^g c for one offset c, so the
whole picture is itself symmetric: world g's content is Q^g applied to world 0's, hence the drawn
world g is Q^g (drawn world 0). For the xz mirror the two worlds sit side by side along y with the
mirror plane between them; for a quarter turn the four worlds sit around the z-axis.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import viser
import viser.transforms as tf

from symdex.dashboard.frames import world_labels
from symdex.groups import Representation

GAP = 0.9  # m between neighbouring worlds' link origins; arms and fingers reach past them


@dataclass(frozen=True)
class WorldLayout:
    offsets: np.ndarray  # (worlds, 3) drawing offset of world g
    centres: np.ndarray  # (worlds, 3) where world g's bodies are drawn, around their mean
    radius: float  # m: horizontal reach of world 0's link origins around their mean
    z_range: tuple[float, float]


def layout_worlds(r3: Representation, positions: np.ndarray) -> WorldLayout:
    """Offsets for the worlds of a rollout whose world 0 has body ``positions`` (bodies, 3)."""
    matrices = r3.matrices()
    centre = positions.mean(axis=0)
    radius = float(np.linalg.norm((positions - centre)[:, :2], axis=1).max())
    # The first direction the group moves to pairwise distinct places (any direction would do for
    # the groups used here; a reflection fixes its own plane's directions).
    for direction in (np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])):
        images = matrices @ direction
        spread = min(np.linalg.norm(a - b) for a, b in itertools.combinations(images, 2)) if len(images) > 1 else 1.0
        if spread > 1e-6:
            break
    else:
        raise ValueError(f"{r3.name} leaves every drawing direction in place")
    offsets = images * (2.0 * radius + GAP) / spread
    centres = offsets + matrices @ centre
    z = positions[:, 2]
    return WorldLayout(offsets, centres, radius, (float(z.min()), float(z.max())))


def add_markers(scene: viser.SceneApi, r3: Representation, layout: WorldLayout
                ) -> tuple[list[viser.LabelHandle], viser.BoxHandle | None]:
    """A label over each world and, for a reflection, a translucent mirror plane through the origin
    (None for a rotation). Returns their handles, for showing and hiding them."""
    top = layout.z_range[1] + 0.3
    labels = [scene.add_label(f"/symmetry/label_{label}", label, position=(centre[0], centre[1], top))
              for label, centre in zip(world_labels(r3.group.order), layout.centres)]
    generator = r3(1).matrix()
    if np.linalg.det(generator) > 0:
        return labels, None
    values, vectors = np.linalg.eig(generator)
    normal = np.real(vectors[:, np.argmin(np.real(values))])
    along = np.cross([0.0, 0.0, 1.0], normal)
    if np.linalg.norm(along) < 1e-6:  # a horizontal mirror plane would hide the worlds; leave it out
        return labels, None
    along /= np.linalg.norm(along)
    frame = np.stack([along, normal, np.cross(along, normal)], axis=1)
    low, high = layout.z_range
    centre = layout.centres.mean(axis=0)
    centre = centre - normal * float(centre @ normal)
    return labels, scene.add_box("/symmetry/mirror_plane", color=(120, 170, 255),
                  dimensions=(2.0 * layout.radius + 0.6, 0.004, high - low + 0.6),
                  opacity=0.25, side="double", cast_shadow=False, receive_shadow=False,
                  wxyz=tf.SO3.from_matrix(frame).wxyz, position=(centre[0], centre[1], (low + high) / 2))
