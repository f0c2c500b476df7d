"""Author the robots and scenes under usd/ from their descriptions.

    python tools/author_usd.py [--out usd]

Writes usd/robots/uf850_allegro_{right,left}.usda (robot_description.py) and usd/scenes/<name>.usda
for every scene of SCENES: the base scenes of symdex/sim/scene_description.py, the scene of every
task in symdex.tasks.TASKS (its folder's scene.py) and the framework demo (framework_demo.py). The
output is a pure function of the descriptions: running the tool twice gives byte-identical files.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdShade, Vt

import coacd  # after pxr: imported before it, coacd makes USD write empty index arrays

# This checkout's scenes, not those of a symdex installed elsewhere.
sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]
from framework_demo import FRAMEWORK_DEMO  # noqa: E402
from robot_description import Body, Joint, Robot, Shape, left_robot, right_robot  # noqa: E402

from symdex.sim.scene_description import (BASE_SCENES, ArticulatedObject, Fixture, Link, MeshSpec,  # noqa: E402
                                          RigidObject, Scene)
from symdex.sim.scene_description import Joint as ObjectJoint  # noqa: E402
from symdex.sim.scene_description import Shape as ObjectShape  # noqa: E402
from symdex.tasks import TASKS  # noqa: E402


def task_scene(env_class: type) -> Scene:
    """A task's scene: the ``SCENE`` of its folder's scene.py, which names the scene its env loads."""
    scene = importlib.import_module(f"{env_class.__module__}.scene").SCENE
    if scene.name != env_class.scene:
        raise ValueError(f"{env_class.__module__}.scene describes {scene.name!r}, but {env_class.__name__} loads "
                         f"{env_class.scene!r}")
    return scene


SCENES: dict[str, Scene] = {scene.name: scene for scene in (
    *BASE_SCENES, *(task_scene(env_class) for env_class, _ in TASKS.values()), FRAMEWORK_DEMO)}

ROBOT_FRICTION = (1.5, 1.0, 0.0)  # static, dynamic, restitution (release)
TABLE_FRICTION = (1.0, 1.0, 0.0)
TABLE_THICKNESS = 0.04
TABLE_HEIGHT = 0.82  # the top is the env frame's z = 0, the floor lies at z = -0.82


def _quat(rot: np.ndarray) -> Gf.Quatf:
    """Rotation matrix -> Gf.Quatf, with w >= 0 so the text is unique."""
    m = Gf.Matrix3d(*rot.T.flatten().tolist())  # Gf matrices are row-vector convention
    q = m.ExtractRotation().GetQuat()
    w, (x, y, z) = q.GetReal(), q.GetImaginary()
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    return Gf.Quatf(_clean(w), Gf.Vec3f(_clean(x), _clean(y), _clean(z)))


def _matrix(q) -> np.ndarray:
    """A (w, x, y, z) quaternion -> rotation matrix."""
    return np.array(Gf.Matrix3d(Gf.Rotation(Gf.Quatd(q[0], *q[1:])))).T  # Gf is row-vector convention


def _clean(v: float) -> float:
    """Round to 1e-9 so tiny platform-dependent residues do not change the written text."""
    r = round(float(v), 9)
    return 0.0 if r == 0 else r


def _vec(v) -> Gf.Vec3f:
    return Gf.Vec3f(*(_clean(x) for x in v))


def _set_pose(xformable: UsdGeom.Xformable, pos, rot: np.ndarray, scale=None) -> None:
    xformable.AddTranslateOp().Set(Gf.Vec3d(*(_clean(x) for x in pos)))
    xformable.AddOrientOp().Set(_quat(rot))
    if scale is not None:
        xformable.AddScaleOp().Set(_vec(scale))


def _physics_material(stage: Usd.Stage, path: str, friction: tuple[float, float, float]) -> UsdShade.Material:
    material = UsdShade.Material.Define(stage, path)
    api = UsdPhysics.MaterialAPI.Apply(material.GetPrim())
    api.CreateStaticFrictionAttr(friction[0])
    api.CreateDynamicFrictionAttr(friction[1])
    api.CreateRestitutionAttr(friction[2])
    return material


def _bind(prim: Usd.Prim, material: UsdShade.Material) -> None:
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(
        material, UsdShade.Tokens.weakerThanDescendants, "physics"
    )


def _shape(stage: Usd.Stage, path: str, shape: Shape, material: UsdShade.Material) -> None:
    if shape.kind == "box":
        geom = UsdGeom.Cube.Define(stage, path)
        geom.CreateSizeAttr(1.0)
        _set_pose(geom, shape.pos, shape.rot, scale=[2 * h for h in shape.size])
    elif shape.kind == "capsule":
        geom = UsdGeom.Capsule.Define(stage, path)
        geom.CreateRadiusAttr(_clean(shape.size[0]))
        geom.CreateHeightAttr(_clean(shape.size[1]))
        geom.CreateAxisAttr(UsdGeom.Tokens.z)
        _set_pose(geom, shape.pos, shape.rot)
    elif shape.kind == "cylinder":
        geom = UsdGeom.Cylinder.Define(stage, path)
        geom.CreateRadiusAttr(_clean(shape.size[0]))
        geom.CreateHeightAttr(_clean(shape.size[1]))
        geom.CreateAxisAttr(UsdGeom.Tokens.z)
        _set_pose(geom, shape.pos, shape.rot)
    elif shape.kind == "sphere":
        geom = UsdGeom.Sphere.Define(stage, path)
        geom.CreateRadiusAttr(_clean(shape.size[0]))
        _set_pose(geom, shape.pos, shape.rot)
    else:
        raise ValueError(f"unknown shape kind {shape.kind!r} at {path}")
    geom.CreateDisplayColorAttr([Gf.Vec3f(*shape.color)])
    UsdPhysics.CollisionAPI.Apply(geom.GetPrim())
    _bind(geom.GetPrim(), material)


def _body(stage: Usd.Stage, root: str, body: Body, material: UsdShade.Material) -> None:
    xform = UsdGeom.Xform.Define(stage, f"{root}/{body.name}")
    _set_pose(xform, body.pos, body.rot)
    prim = xform.GetPrim()
    UsdPhysics.RigidBodyAPI.Apply(prim)
    mass = UsdPhysics.MassAPI.Apply(prim)
    mass.CreateMassAttr(_clean(body.mass))
    mass.CreateCenterOfMassAttr(_vec(body.com))
    values, vectors = np.linalg.eigh(body.inertia)
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] = -vectors[:, 0]
    mass.CreateDiagonalInertiaAttr(_vec(values))
    mass.CreatePrincipalAxesAttr(_quat(vectors))
    # Gravity is off on the robot in the release; MuJoCo compensates it exactly per body.
    prim.CreateAttribute("mjc:gravcomp", Sdf.ValueTypeNames.Float).Set(1.0)
    for shape in body.shapes:
        _shape(stage, f"{root}/{body.name}/{shape.name}", shape, material)


def _joint_frame(axis: np.ndarray) -> np.ndarray:
    """A rotation whose x-axis is ``axis``: USD revolute joints turn about a principal axis."""
    x = axis / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = np.cross(helper, x)
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])


def _attach(joint: UsdPhysics.Joint, root: str, parent: tuple, child: tuple, anchor: np.ndarray, axis: np.ndarray
            ) -> None:
    """Connect two bodies, each (name, position, rotation) in the frame of ``root``, at ``anchor``
    with the joint's x-axis along ``axis`` (both in that frame)."""
    frame = _joint_frame(axis)
    (parent_name, parent_pos, parent_rot), (child_name, child_pos, child_rot) = parent, child
    joint.CreateBody0Rel().SetTargets([f"{root}/{parent_name}"])
    joint.CreateBody1Rel().SetTargets([f"{root}/{child_name}"])
    joint.CreateLocalPos0Attr(_vec(parent_rot.T @ (anchor - parent_pos)))
    joint.CreateLocalRot0Attr(_quat(parent_rot.T @ frame))
    joint.CreateLocalPos1Attr(_vec(child_rot.T @ (anchor - child_pos)))
    joint.CreateLocalRot1Attr(_quat(child_rot.T @ frame))
    joint.CreateAxisAttr(UsdPhysics.Tokens.x)


def _revolute(stage: Usd.Stage, root: str, joint: Joint, bodies: dict[str, Body], default_q: float) -> None:
    prim_joint = UsdPhysics.RevoluteJoint.Define(stage, f"{root}/joints/{joint.name}")
    parent, child = bodies[joint.parent], bodies[joint.child]
    _attach(prim_joint, root, (parent.name, parent.pos, parent.rot), (child.name, child.pos, child.rot),
            joint.anchor, joint.axis)
    prim_joint.CreateLowerLimitAttr(_clean(math.degrees(joint.lower)))
    prim_joint.CreateUpperLimitAttr(_clean(math.degrees(joint.upper)))
    drive = UsdPhysics.DriveAPI.Apply(prim_joint.GetPrim(), "angular")
    drive.CreateTypeAttr("force")
    # USD angular drive gains are per degree.
    drive.CreateStiffnessAttr(_clean(joint.stiffness * math.pi / 180.0))
    drive.CreateDampingAttr(_clean(joint.damping * math.pi / 180.0))
    drive.CreateTargetPositionAttr(0.0)
    prim_joint.GetPrim().CreateAttribute("newton:armature", Sdf.ValueTypeNames.Float).Set(joint.armature)
    # The release's default pose, as the joint's initial state (degrees, like every USD angle).
    prim_joint.GetPrim().CreateAttribute("state:angular:physics:position", Sdf.ValueTypeNames.Float).Set(
        _clean(math.degrees(default_q)))


def _hand_mount(stage: Usd.Stage, root: str, flange: Body, palm: Body) -> None:
    mount = UsdPhysics.FixedJoint.Define(stage, f"{root}/joints/hand_mount")
    mount.CreateBody0Rel().SetTargets([f"{root}/{flange.name}"])
    mount.CreateBody1Rel().SetTargets([f"{root}/{palm.name}"])
    mount.CreateLocalPos0Attr(_vec(flange.rot.T @ (palm.pos - flange.pos)))
    mount.CreateLocalRot0Attr(_quat(flange.rot.T @ palm.rot))
    mount.CreateLocalPos1Attr(Gf.Vec3f(0, 0, 0))
    mount.CreateLocalRot1Attr(Gf.Quatf(1, 0, 0, 0))


def _articulation_root(prim: Usd.Prim, role: str) -> None:
    """Newton imports one articulation per root; the role tells a robot from an articulated object."""
    UsdPhysics.ArticulationRootAPI.Apply(prim)
    prim.CreateAttribute("symdex:role", Sdf.ValueTypeNames.String).Set(role)


def _root_joint(stage: Usd.Stage, root: str, base: str) -> None:
    fixed = UsdPhysics.FixedJoint.Define(stage, f"{root}/joints/root_joint")
    # Anchored to the articulation's own root prim, not to the world, so the placement of the root
    # in a scene carries over to the base (an empty body0 would pin the base to the world origin).
    fixed.CreateBody0Rel().SetTargets([root])
    fixed.CreateBody1Rel().SetTargets([f"{root}/{base}"])


def write_robot(robot: Robot, path: Path) -> None:
    stage = _new_stage(path)
    _stage_metadata(stage)
    root = f"/{robot.name}"
    root_prim = UsdGeom.Xform.Define(stage, root).GetPrim()
    stage.SetDefaultPrim(root_prim)
    _articulation_root(root_prim, "robot")
    root_prim.CreateAttribute("physxArticulation:enabledSelfCollisions", Sdf.ValueTypeNames.Bool).Set(False)
    root_prim.CreateAttribute("symdex:palmBody", Sdf.ValueTypeNames.String).Set(robot.palm_body)
    root_prim.CreateAttribute("symdex:fingertipBodies", Sdf.ValueTypeNames.StringArray).Set(
        Vt.StringArray(list(robot.fingertip_bodies)))
    material = _physics_material(stage, f"{root}/materials/robot", ROBOT_FRICTION)
    bodies = {b.name: b for b in robot.bodies}
    for body in robot.bodies:
        _body(stage, root, body, material)
    UsdGeom.Scope.Define(stage, f"{root}/joints")
    _root_joint(stage, root, robot.bodies[0].name)
    # The canonical joint order (arm, then the hand finger by finger) is the depth-first order in
    # which Newton's importer lays out the tree, so joint arrays need no reindexing.
    arm_count = sum(1 for j in robot.joints if bodies[j.child].part == "arm")
    for index, (joint, q) in enumerate(zip(robot.joints, robot.default_q)):
        if index == arm_count:
            _hand_mount(stage, root, bodies[robot.extra["mount_parent"]], bodies[robot.palm_body])
        _revolute(stage, root, joint, bodies, q)
    stage.GetRootLayer().Save()


def _static_box(stage: Usd.Stage, path: str, center, half, color, material: UsdShade.Material) -> None:
    _shape(stage, path, Shape(path.rsplit("/", 1)[-1], "box", np.asarray(center, float), np.eye(3), tuple(half), color),
           material)


def _stage_metadata(stage: Usd.Stage) -> None:
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)


def _scene_stage(path: Path) -> Usd.Stage:
    stage = _new_stage(path)
    _stage_metadata(stage)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    scene = UsdPhysics.Scene.Define(stage, "/World/physics")
    scene.CreateGravityDirectionAttr(Gf.Vec3f(0, 0, -1))
    scene.CreateGravityMagnitudeAttr(9.81)
    return stage


def _table(stage: Usd.Stage, size: tuple[float, float]) -> None:
    """A table whose top surface is the env frame's z = 0, on a floor at z = -TABLE_HEIGHT."""
    material = _physics_material(stage, "/World/materials/table", TABLE_FRICTION)
    UsdGeom.Xform.Define(stage, "/World/table")
    hx, hy = size[0] / 2, size[1] / 2
    _static_box(stage, "/World/table/top", (0, 0, -TABLE_THICKNESS / 2), (hx, hy, TABLE_THICKNESS / 2),
                (0.55, 0.42, 0.30), material)
    leg_half = (TABLE_HEIGHT - TABLE_THICKNESS) / 2
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        _static_box(stage, f"/World/table/leg{i}", (sx * (hx - 0.04), sy * (hy - 0.04), -TABLE_THICKNESS - leg_half),
                    (0.025, 0.025, leg_half), (0.35, 0.27, 0.2), material)
    _static_box(stage, "/World/ground", (0, 0, -TABLE_HEIGHT - 0.05), (2.0, 2.0, 0.05), (0.5, 0.5, 0.5), material)


def _place_robot(stage: Usd.Stage, name: str, file: Path, position, yaw_deg: float = 0.0) -> None:
    prim = stage.DefinePrim(f"/World/{name}", "Xform")
    prim.GetReferences().AddReference(Path("..", file.parent.name, file.name).as_posix())
    xform = UsdGeom.Xformable(prim)
    xform.AddTranslateOp().Set(Gf.Vec3d(*(_clean(x) for x in position)))
    if yaw_deg:
        xform.AddRotateZOp().Set(float(yaw_deg))


def convex_hulls(spec: MeshSpec) -> list[tuple[np.ndarray, np.ndarray]]:
    """The mesh of ``spec`` as convex hulls (vertices, triangles), as many as it states."""
    mesh = spec.build()
    coacd.set_log_level("error")
    # merge enforces the hull count, decimate the vertex cap; the seed makes the cuts repeat.
    parts = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=spec.threshold,
                            max_convex_hull=spec.hulls // 2 if spec.mirror_y else spec.hulls, merge=True,
                            decimate=True, max_ch_vertex=spec.max_hull_vertices, seed=spec.seed)
    hulls = [(np.asarray(v, dtype=float), np.asarray(f, dtype=int)) for v, f in parts]
    if spec.mirror_y:
        hulls += [(v * (1.0, -1.0, 1.0), f[:, ::-1]) for v, f in hulls]  # a reflection flips the winding
    most = max(len(v) for v, _ in hulls)
    if len(hulls) != spec.hulls or most > spec.max_hull_vertices:
        raise ValueError(f"coacd gave {len(hulls)} hulls of up to {most} vertices; the description states "
                         f"{spec.hulls} of at most {spec.max_hull_vertices}")
    return hulls


def _hulls(stage: Usd.Stage, path: str, shape: ObjectShape, material: UsdShade.Material) -> None:
    """A mesh shape: one UsdGeom.Mesh collider per convex hull, each imported as its own convex hull."""
    group = UsdGeom.Xform.Define(stage, path)
    _set_pose(group, shape.pos, _matrix(shape.rot))
    for i, (vertices, triangles) in enumerate(convex_hulls(shape.mesh)):
        hull = UsdGeom.Mesh.Define(stage, f"{path}/hull{i:02d}")
        hull.CreatePointsAttr(Vt.Vec3fArray([_vec(v) for v in vertices]))
        hull.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(triangles)))
        hull.CreateFaceVertexIndicesAttr(Vt.IntArray(triangles.ravel().tolist()))
        hull.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # a polyhedron, not a subdivision cage
        hull.CreateDisplayColorAttr([Gf.Vec3f(*shape.color)])
        prim = hull.GetPrim()
        UsdPhysics.CollisionAPI.Apply(prim)
        UsdPhysics.MeshCollisionAPI.Apply(prim).CreateApproximationAttr(UsdPhysics.Tokens.convexHull)
        prim.CreateAttribute("newton:maxHullVertices", Sdf.ValueTypeNames.Int, variability=Sdf.VariabilityUniform
                             ).Set(shape.mesh.max_hull_vertices)
        _bind(prim, material)


def _shapes(stage: Usd.Stage, path: str, shapes: tuple[ObjectShape, ...], material: UsdShade.Material) -> None:
    for shape in shapes:
        if shape.kind == "mesh":
            _hulls(stage, f"{path}/{shape.name}", shape, material)
        else:
            _shape(stage, f"{path}/{shape.name}", Shape(shape.name, shape.kind, np.asarray(shape.pos, float),
                                                         _matrix(shape.rot), shape.size, shape.color), material)


def _rigid_body(prim: Usd.Prim, link: Link) -> None:
    UsdPhysics.RigidBodyAPI.Apply(prim)
    mass = UsdPhysics.MassAPI.Apply(prim)
    if link.density is not None:
        mass.CreateDensityAttr(_clean(link.density))
        return
    mass.CreateMassAttr(_clean(link.mass))
    if link.inertia is not None:
        mass.CreateCenterOfMassAttr(Gf.Vec3f(0, 0, 0))
        mass.CreateDiagonalInertiaAttr(_vec(link.inertia))
        mass.CreatePrincipalAxesAttr(Gf.Quatf(1, 0, 0, 0))


def _object_joint(stage: Usd.Stage, root: str, joint: ObjectJoint, links: dict[str, tuple]) -> None:
    revolute = joint.kind == "revolute"
    prim_joint = (UsdPhysics.RevoluteJoint if revolute else UsdPhysics.PrismaticJoint).Define(
        stage, f"{root}/joints/{joint.name}")
    _attach(prim_joint, root, links[joint.parent], links[joint.child], np.asarray(joint.anchor, float),
            np.asarray(joint.axis, float))
    # USD angles are in degrees, and so are angular limits and Newton's angular damping.
    to_usd = math.degrees if revolute else float
    prim_joint.CreateLowerLimitAttr(_clean(to_usd(joint.limits[0])))
    prim_joint.CreateUpperLimitAttr(_clean(to_usd(joint.limits[1])))
    prim = prim_joint.GetPrim()
    # Newton's joint schema has no passive spring; MuJoCo's joint stiffness (SI units, per radian)
    # is read through the attributes SolverMuJoCo registers. No drive: an object is not actuated.
    prim.CreateAttribute("mjc:stiffness", Sdf.ValueTypeNames.Float).Set(_clean(joint.stiffness))
    prim.CreateAttribute("newton:damping", Sdf.ValueTypeNames.Float).Set(
        _clean(joint.damping * (math.pi / 180.0 if revolute else 1.0)))
    prim.CreateAttribute("newton:friction", Sdf.ValueTypeNames.Float).Set(_clean(joint.friction))
    prim.CreateAttribute("newton:armature", Sdf.ValueTypeNames.Float).Set(_clean(joint.armature))
    if joint.limit_timeconst is not None:
        prim.CreateAttribute("mjc:solreflimit", Sdf.ValueTypeNames.Float2).Set(Gf.Vec2f(joint.limit_timeconst, 1.0))


def _articulation(stage: Usd.Stage, root: str, obj: ArticulatedObject, material: UsdShade.Material) -> None:
    for link in obj.links:
        body = UsdGeom.Xform.Define(stage, f"{root}/{link.name}")
        _set_pose(body, link.pos, _matrix(link.rot))
        _rigid_body(body.GetPrim(), link)
        _shapes(stage, f"{root}/{link.name}", link.shapes, material)
    UsdGeom.Scope.Define(stage, f"{root}/joints")
    if obj.fixed:
        _root_joint(stage, root, obj.links[0].name)
    frames = {link.name: (link.name, np.asarray(link.pos, float), _matrix(link.rot)) for link in obj.links}
    for joint in obj.joints:
        _object_joint(stage, root, joint, frames)


def _object(stage: Usd.Stage, obj: RigidObject | ArticulatedObject | Fixture) -> None:
    """One object under /World, its material beside it. A rigid object or a fixture is told apart by
    USD physics alone (a free body, colliders without one); an articulation root carries its role."""
    root = f"/World/{obj.name}"
    xform = UsdGeom.Xform.Define(stage, root)
    _set_pose(xform, obj.pos, _matrix(obj.rot))
    if isinstance(obj, RigidObject):
        _rigid_body(xform.GetPrim(), obj)
    elif isinstance(obj, ArticulatedObject):
        _articulation_root(xform.GetPrim(), obj.role)
    material = _physics_material(stage, f"{root}_material", obj.friction)
    if isinstance(obj, ArticulatedObject):
        _articulation(stage, root, obj, material)
    else:
        _shapes(stage, root, obj.shapes, material)


def write_scene(scene: Scene, path: Path, robot_files: dict[str, Path]) -> None:
    if scene.base is None:
        stage = _scene_stage(path)
    else:
        stage = _new_stage(path)
        _stage_metadata(stage)
        stage.GetRootLayer().defaultPrim = "World"
        stage.GetRootLayer().subLayerPaths.append(f"./{scene.base}.usda")
    if scene.multiccd:
        stage.OverridePrim("/World/physics").CreateAttribute("mjc:flag:multiccd", Sdf.ValueTypeNames.Bool).Set(True)
    if scene.table is not None:
        _table(stage, scene.table)
    for robot in scene.robots:
        _place_robot(stage, robot.name, robot_files[robot.robot], robot.pos, robot.yaw_deg)
    for obj in scene.objects:
        _object(stage, obj)
    stage.GetRootLayer().Save()


def _new_stage(path: Path) -> Usd.Stage:
    """A stage whose root layer is ``path``, so relative references resolve while authoring."""
    path.parent.mkdir(parents=True, exist_ok=True)
    layer = Sdf.Layer.FindOrOpen(str(path))
    if layer is not None:
        layer.Clear()
        return Usd.Stage.Open(layer)
    return Usd.Stage.CreateNew(str(path))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "usd")
    args = parser.parse_args(argv)
    robots = {"right": right_robot(), "left": left_robot()}
    files = {}
    for side, robot in robots.items():
        files[side] = args.out / "robots" / f"{robot.name}.usda"
        write_robot(robot, files[side])
    for scene in SCENES.values():
        write_scene(scene, args.out / "scenes" / f"{scene.name}.usda", files)
    for f in sorted(args.out.rglob("*.usda")):
        print(f"wrote {f}")


if __name__ == "__main__":
    main()
