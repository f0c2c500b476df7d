"""Author the robots and scenes under usd/ from the numbers in robot_description.py.

    python tools/author_usd.py [--out usd]

Writes usd/robots/uf850_allegro_{right,left}.usda and the scenes usd/scenes/tabletop.usda (the
bimanual robot), usd/scenes/box_lift.usda (tabletop + box) and usd/scenes/four_arm_table.usda
(four arms, C4). The output is a
pure function of the description: running the tool twice gives byte-identical files.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdShade, Vt

sys.path.insert(0, str(Path(__file__).resolve().parent))
from robot_description import Body, Joint, Robot, Shape, box_inertia, left_robot, right_robot  # noqa: E402

ROBOT_FRICTION = (1.5, 1.0, 0.0)  # static, dynamic, restitution (release)
TABLE_FRICTION = (1.0, 1.0, 0.0)
TABLE_SIZE = (0.8, 1.2)  # x, y: the 1.2 x 0.8 m top, long side across the two arms
TABLE_THICKNESS = 0.04
TABLE_HEIGHT = 0.82  # the top is the env frame's z = 0, the floor lies at z = -0.82
ROBOT_BASES = {"right": (-0.274, -0.475, 0.01), "left": (-0.274, 0.475, 0.01)}
# A cardboard tote: 0.2 x 0.3 x 0.15 m, 0.3 kg (the middle of the release's [0.1, 0.5] kg mass
# randomisation), long side between the hands; friction at the middle of the [0.24, 1.6] range.
BOX_LIFT_BOX = {"half_extents": (0.1, 0.15, 0.075), "mass": 0.3, "x": 0.1, "friction": (0.92, 0.92, 0.0)}
FOUR_ARM_TABLE = 1.2
FOUR_ARM_BASE = (-0.55, 0.0, 0.01)  # arm 0; arm k is turned k quarter turns about the table's centre


def _quat(rot: np.ndarray) -> Gf.Quatf:
    """Rotation matrix -> Gf.Quatf, with w >= 0 so the text is unique."""
    m = Gf.Matrix3d(*rot.T.flatten().tolist())  # Gf matrices are row-vector convention
    q = m.ExtractRotation().GetQuat()
    w, (x, y, z) = q.GetReal(), q.GetImaginary()
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    return Gf.Quatf(_clean(w), Gf.Vec3f(_clean(x), _clean(y), _clean(z)))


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


def _revolute(stage: Usd.Stage, root: str, joint: Joint, bodies: dict[str, Body], default_q: float) -> None:
    prim_joint = UsdPhysics.RevoluteJoint.Define(stage, f"{root}/joints/{joint.name}")
    parent, child = bodies[joint.parent], bodies[joint.child]
    frame = _joint_frame(joint.axis)
    prim_joint.CreateBody0Rel().SetTargets([f"{root}/{parent.name}"])
    prim_joint.CreateBody1Rel().SetTargets([f"{root}/{child.name}"])
    prim_joint.CreateLocalPos0Attr(_vec(parent.rot.T @ (joint.anchor - parent.pos)))
    prim_joint.CreateLocalRot0Attr(_quat(parent.rot.T @ frame))
    prim_joint.CreateLocalPos1Attr(_vec(child.rot.T @ (joint.anchor - child.pos)))
    prim_joint.CreateLocalRot1Attr(_quat(child.rot.T @ frame))
    prim_joint.CreateAxisAttr(UsdPhysics.Tokens.x)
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


def write_robot(robot: Robot, path: Path) -> None:
    stage = _new_stage(path)
    _stage_metadata(stage)
    root = f"/{robot.name}"
    root_prim = UsdGeom.Xform.Define(stage, root).GetPrim()
    stage.SetDefaultPrim(root_prim)
    UsdPhysics.ArticulationRootAPI.Apply(root_prim)
    root_prim.CreateAttribute("physxArticulation:enabledSelfCollisions", Sdf.ValueTypeNames.Bool).Set(False)
    root_prim.CreateAttribute("symdex:palmBody", Sdf.ValueTypeNames.String).Set(robot.palm_body)
    root_prim.CreateAttribute("symdex:fingertipBodies", Sdf.ValueTypeNames.StringArray).Set(
        Vt.StringArray(list(robot.fingertip_bodies)))
    material = _physics_material(stage, f"{root}/materials/robot", ROBOT_FRICTION)
    bodies = {b.name: b for b in robot.bodies}
    for body in robot.bodies:
        _body(stage, root, body, material)
    UsdGeom.Scope.Define(stage, f"{root}/joints")
    base = robot.bodies[0]
    fixed = UsdPhysics.FixedJoint.Define(stage, f"{root}/joints/root_joint")
    # Anchored to the robot's own root prim, not to the world, so the placement of the reference
    # in a scene carries over to the base (an empty body0 would pin the base to the world origin).
    fixed.CreateBody0Rel().SetTargets([root])
    fixed.CreateBody1Rel().SetTargets([f"{root}/{base.name}"])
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


def write_tabletop(path: Path, robot_files: dict[str, Path]) -> None:
    """The bimanual scene: both robots on the table, mirror images through the env xz-plane."""
    stage = _scene_stage(path)
    _table(stage, TABLE_SIZE)
    for side, file in robot_files.items():
        _place_robot(stage, f"{side}_robot", file, ROBOT_BASES[side])
    stage.GetRootLayer().Save()


def write_four_arm_table(path: Path, right_file: Path) -> None:
    """Four right-handed robots around a square table, each a quarter turn of the previous (C4)."""
    stage = _scene_stage(path)
    _table(stage, (FOUR_ARM_TABLE, FOUR_ARM_TABLE))
    for k in range(4):
        angle = math.pi / 2 * k
        x, y, z = FOUR_ARM_BASE
        position = (x * math.cos(angle) - y * math.sin(angle), x * math.sin(angle) + y * math.cos(angle), z)
        _place_robot(stage, f"arm{k}", right_file, position, 90.0 * k)
    stage.GetRootLayer().Save()


def _free_box(stage: Usd.Stage, path: str, center, half, mass: float, color, friction) -> None:
    """A free rigid box with the inertia of a solid box of that mass, resting where it is placed."""
    xform = UsdGeom.Xform.Define(stage, path)
    _set_pose(xform, center, np.eye(3))
    prim = xform.GetPrim()
    UsdPhysics.RigidBodyAPI.Apply(prim)
    mass_api = UsdPhysics.MassAPI.Apply(prim)
    mass_api.CreateMassAttr(mass)
    mass_api.CreateCenterOfMassAttr(Gf.Vec3f(0, 0, 0))
    mass_api.CreateDiagonalInertiaAttr(_vec(np.diag(box_inertia(mass, half))))
    mass_api.CreatePrincipalAxesAttr(Gf.Quatf(1, 0, 0, 0))
    material = _physics_material(stage, f"{path}_material", friction)
    _shape(stage, f"{path}/collision", Shape("collision", "box", np.zeros(3), np.eye(3), tuple(half), color), material)


def write_box_lift(path: Path, tabletop: Path) -> None:
    """Box-lift: the bimanual tabletop plus a free box between the hands, centred on the mirror plane."""
    stage = _new_stage(path)
    _stage_metadata(stage)
    stage.GetRootLayer().defaultPrim = "World"
    stage.GetRootLayer().subLayerPaths.append(f"./{tabletop.name}")
    half = BOX_LIFT_BOX["half_extents"]
    _free_box(stage, "/World/box", (BOX_LIFT_BOX["x"], 0.0, half[2]), half, BOX_LIFT_BOX["mass"],
              (0.75, 0.55, 0.25), BOX_LIFT_BOX["friction"])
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
    write_tabletop(args.out / "scenes" / "tabletop.usda", files)
    write_box_lift(args.out / "scenes" / "box_lift.usda", args.out / "scenes" / "tabletop.usda")
    write_four_arm_table(args.out / "scenes" / "four_arm_table.usda", files["right"])
    for f in sorted(args.out.rglob("*.usda")):
        print(f"wrote {f}")


if __name__ == "__main__":
    main()
