"""The committed usd/ is the authoring tool's output, reproducibly, and carries what the release says."""

import filecmp
import importlib
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdPhysics

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import author_usd  # noqa: E402
from author_usd import SCENES  # noqa: E402

from symdex.tasks import TASKS  # noqa: E402


def author(out: Path) -> None:
    subprocess.run([sys.executable, str(ROOT / "tools" / "author_usd.py"), "--out", str(out)], check=True,
                   capture_output=True)


def test_a_fresh_process_of_the_tool_writes_the_committed_files_byte_for_byte(tmp_path):
    """The committed files came from another process of the tool (another hash seed), so one fresh run
    that matches them byte for byte shows both that usd/ is current and that the output is reproducible."""
    author(tmp_path)
    files = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*.usda"))
    assert {str(f) for f in files} == {"robots/uf850_allegro_right.usda", "robots/uf850_allegro_left.usda",
                                       *(f"scenes/{name}.usda" for name in SCENES)}
    for f in files:
        assert filecmp.cmp(tmp_path / f, ROOT / "usd" / f, shallow=False), f"usd/{f} is stale: rerun the tool"


def test_each_task_scene_comes_from_its_folder_under_its_env_scene_name():
    for env_class, _ in TASKS.values():
        assert SCENES[env_class.scene] is importlib.import_module(f"{env_class.__module__}.scene").SCENE
    stray = type("StrayEnv", (), {"scene": "tabletop", "__module__": "symdex.tasks.box_lift"})
    with pytest.raises(ValueError, match="symdex.tasks.box_lift.scene describes 'box_lift', but StrayEnv loads "
                                         "'tabletop'"):
        author_usd.task_scene(stray)


@pytest.fixture(scope="module")
def robots():
    return {side: Usd.Stage.Open(str(ROOT / "usd" / "robots" / f"uf850_allegro_{side}.usda")) for side in ("right", "left")}


def revolute_joints(stage):
    return [UsdPhysics.RevoluteJoint(p) for p in stage.Traverse() if p.IsA(UsdPhysics.RevoluteJoint)]


def test_robot_files_have_22_named_driven_joints_with_release_gains(robots):
    for side, stage in robots.items():
        joints = revolute_joints(stage)
        assert len(joints) == 22
        names = [j.GetPrim().GetName() for j in joints]
        assert names[:6] == [f"{side}_joint{i}" for i in range(1, 7)]
        drive = UsdPhysics.DriveAPI(joints[0].GetPrim(), "angular")
        # Per-degree gains: 2000 N m/rad -> 2000 pi / 180 N m/deg.
        assert drive.GetStiffnessAttr().Get() == pytest.approx(2000 * math.pi / 180, rel=1e-6)
        thumb = next(j for j in joints if j.GetPrim().GetName().endswith("jth3"))
        assert UsdPhysics.DriveAPI(thumb.GetPrim(), "angular").GetStiffnessAttr().Get() == pytest.approx(
            1270 * math.pi / 180, rel=1e-6)
        for prim in stage.Traverse():
            if prim.HasAPI(UsdPhysics.CollisionAPI):
                assert UsdGeom.Gprim(prim).GetDisplayColorAttr().Get(), f"{prim.GetPath()} has no colour"


def test_left_limits_are_the_mirrored_right_limits(robots):
    right, left = (revolute_joints(robots[s]) for s in ("right", "left"))
    flipped = {"joint1", "joint4", "joint6", "jif1", "jmf1", "jpf1"}
    for r, l in zip(right, left):
        name = r.GetPrim().GetName().split("_", 1)[1]
        lo, hi = r.GetLowerLimitAttr().Get(), r.GetUpperLimitAttr().Get()
        expected = (-hi, -lo) if name in flipped else (lo, hi)
        assert (l.GetLowerLimitAttr().Get(), l.GetUpperLimitAttr().Get()) == pytest.approx(expected), name


def test_robot_mass_is_realistic(robots):
    for stage in robots.values():
        masses = {p.GetName(): UsdPhysics.MassAPI(p).GetMassAttr().Get()
                  for p in stage.Traverse() if p.HasAPI(UsdPhysics.MassAPI)}
        arm = sum(v for k, v in masses.items() if "link" in k and "palm" not in k)
        hand = sum(v for k, v in masses.items() if "link" not in k or "palm" in k)
        assert 16.0 < arm < 17.5  # UF850 links 13.9 kg + base
        assert 0.9 < hand < 1.1  # Allegro V4 is about 1 kg


def test_scene_places_the_robots_symmetrically():
    stage = Usd.Stage.Open(str(ROOT / "usd" / "scenes" / "tabletop.usda"))
    cache = UsdGeom.XformCache()
    right = cache.GetLocalToWorldTransform(stage.GetPrimAtPath("/World/right_robot")).ExtractTranslation()
    left = cache.GetLocalToWorldTransform(stage.GetPrimAtPath("/World/left_robot")).ExtractTranslation()
    np.testing.assert_allclose(right, (-0.274, -0.475, 0.01))
    np.testing.assert_allclose(left, (right[0], -right[1], right[2]))


def test_newton_reads_gains_in_radians_and_the_armature(tabletop):
    model = tabletop.model
    ke, kd = model.joint_target_ke.numpy()[:44], model.joint_target_kd.numpy()[:44]
    assert ke[0] == pytest.approx(2000, rel=1e-5) and kd[0] == pytest.approx(16, rel=1e-5)
    names = [n for r in tabletop.robots for n in r.joint_names]
    assert ke[names.index("jth3")] == pytest.approx(1270, rel=1e-5)
    assert model.joint_armature.numpy()[0] == pytest.approx(0.1, rel=1e-5)
