"""Where the authored USD files live and what they say about the robots beyond physics."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

USD_ROOT = Path(__file__).resolve().parents[2] / "usd"


class AssetError(FileNotFoundError):
    """A scene or robot file is missing or lacks what SYMDEX needs from it."""


def scene_path(name: str) -> Path:
    """``usd/scenes/<name>.usda``; a path to an existing file is accepted as it is."""
    candidate = Path(name)
    if candidate.suffix and candidate.is_file():
        return candidate.resolve()
    path = USD_ROOT / "scenes" / f"{name}.usda"
    if not path.is_file():
        available = scene_names()
        # Regenerating helps a checkout without the authored files, not a misspelt name.
        advice = "" if available else " Regenerate the assets with `python tools/author_usd.py`."
        raise AssetError(f"scene {name!r} not found at {path}; available scenes: {available or 'none'}.{advice}")
    return path


def scene_names() -> list[str]:
    """The scenes of ``usd/scenes``, by name."""
    return sorted(p.stem for p in (USD_ROOT / "scenes").glob("*.usda"))


@dataclass(frozen=True)
class RobotInfo:
    """What the simulation needs to know about one robot of a scene, read from its USD prim."""

    prim_path: str
    joint_paths: tuple[str, ...]  # revolute joints' prim paths, in the order Newton lays them out
    default_q: tuple[float, ...]  # rad
    palm_body: str
    fingertip_bodies: tuple[str, ...]

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(p.rsplit("/", 1)[-1] for p in self.joint_paths)


ROLES = ("robot", "object", "fixture")


def read_robots(path: Path) -> list[RobotInfo]:
    """Every prim whose ``symdex:role`` is "robot", in stage order. Articulated objects and fixtures
    are articulation roots too; their role keeps them out."""
    from pxr import Usd, UsdPhysics

    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise AssetError(f"cannot open USD stage {path}")
    robots = []
    for prim in stage.Traverse():
        role = prim.GetAttribute("symdex:role").Get()
        if prim.HasAPI(UsdPhysics.ArticulationRootAPI) and role not in ROLES:
            raise AssetError(f"{path}: articulation {prim.GetPath()} has symdex:role {role!r}, not one of {ROLES}")
        if role != "robot":
            continue
        palm = prim.GetAttribute("symdex:palmBody")
        tips = prim.GetAttribute("symdex:fingertipBodies")
        if not palm.IsValid() or not tips.IsValid():
            raise AssetError(f"{path}: robot {prim.GetPath()} lacks symdex:palmBody / symdex:fingertipBodies")
        names, defaults = [], []
        for joint in Usd.PrimRange(prim):
            if joint.IsA(UsdPhysics.RevoluteJoint):
                names.append(str(joint.GetPath()))
                state = joint.GetAttribute("state:angular:physics:position")
                defaults.append(math.radians(state.Get()) if state.IsValid() and state.Get() is not None else 0.0)
        robots.append(RobotInfo(str(prim.GetPath()), tuple(names), tuple(defaults), palm.Get(), tuple(tips.Get())))
    if not robots:
        raise AssetError(f"{path}: no robot (a prim with symdex:role = \"robot\") in the scene")
    return robots
