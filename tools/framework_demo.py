"""The framework demo, a scene of no task: every kind of shape, a coacd mesh, an articulated
fixture. A 14 cm plastic bowl (12 hulls of at most 32 vertices) with a ball in it, a cabinet on the
table's far side whose drawer slides out towards the robots, and a small static tote on the near
side; every object is centred on the mirror plane. The hulls fill the bowl's floor about 4 mm
higher than the mesh (coacd's concavity bound), hence the ball's drop. (A bottle standing on the
cabinet was tried and left out: MuJoCo's cylinder-box contacts are not mirror-symmetric, and it
drifted 1e-4 m from its mirror image within 20 steps.)"""

from __future__ import annotations

import math
from functools import partial

import numpy as np
import trimesh

from symdex.sim.scene_description import (CLEARANCE, STEEL, TRAY, WOOD, ArticulatedObject, Fixture, Joint, Link,
                                          MeshSpec, RigidObject, Scene, Shape, box)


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
        box("bottom", (0.0, 0.0, t), (hx, hy, t), WOOD),
        box("top", (0.0, 0.0, 2 * hz - t), (hx, hy, t), WOOD),
        box("side_left", (0.0, hy - t, hz), (hx, t, hz - PANEL), WOOD),
        box("side_right", (0.0, -(hy - t), hz), (hx, t, hz - PANEL), WOOD),
        box("back", (hx - t, 0.0, hz), (t, hy - PANEL, hz - PANEL), WOOD),
    ), density=600.0)
    # The tray fits inside with 5 mm to spare; parent and child of a joint do not collide.
    depth, width, wall_h = hx - PANEL - 0.005, hy - PANEL - 0.005, 0.03
    floor_z = PANEL + 0.005 + t
    drawer = Link("drawer", (
        box("floor", (-PANEL, 0.0, floor_z), (depth, width, t), TRAY),
        box("front", (-(hx - t), 0.0, hz), (t, width, hz - PANEL - 0.005), TRAY),
        box("back", (depth - PANEL - t, 0.0, floor_z + wall_h), (t, width, wall_h), TRAY),
        box("side_left", (-PANEL, width - t, floor_z + wall_h), (depth, t, wall_h), TRAY),
        box("side_right", (-PANEL, -(width - t), floor_z + wall_h), (depth, t, wall_h), TRAY),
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


BOWL_X, BOWL_Z = -0.02, CLEARANCE
BALL_RADIUS = 0.02
TOTE = (0.35, 0.35, 0.38)
FRAMEWORK_DEMO = Scene("framework_demo", base="tabletop", objects=(
    RigidObject("bowl", (Shape("hulls", "mesh", color=(0.3, 0.55, 0.8), mesh=BOWL),), pos=(BOWL_X, 0.0, BOWL_Z),
                mass=0.15, friction=(0.8, 0.8, 0.0)),
    RigidObject("ball", (Shape("collision", "sphere", (BALL_RADIUS,), color=(0.85, 0.2, 0.2)),),
                pos=(BOWL_X, 0.0, BOWL_Z + BOWL_WALL + BALL_RADIUS + 0.006), density=1100.0, friction=(0.9, 0.9, 0.0)),
    _cabinet(),
    Fixture("tote", (
        box("floor", (0.0, 0.0, 0.0025), (0.045, 0.08, 0.0025), TOTE),
        box("wall_left", (0.0, 0.0775, 0.025), (0.045, 0.0025, 0.025), TOTE),
        box("wall_right", (0.0, -0.0775, 0.025), (0.045, 0.0025, 0.025), TOTE),
        box("wall_far", (0.0425, 0.0, 0.025), (0.0025, 0.075, 0.025), TOTE),
        box("wall_near", (-0.0425, 0.0, 0.025), (0.0025, 0.075, 0.025), TOTE),
    ), pos=(-0.2, 0.0, 0.0)),
), multiccd=True)
