"""Task registry: one module per task, each declaring its scene, subtasks, terms and success."""

from __future__ import annotations

from .base import EnvConfig, TaskEnv
from .bowl_stir import BowlStirConfig, BowlStirEnv
from .box_lift import BoxLiftConfig, BoxLiftEnv
from .drawer_insert import DrawerInsertConfig, DrawerInsertEnv
from .four_arm_box import FourArmBoxConfig, FourArmBoxEnv
from .handover import HandoverConfig, HandoverEnv
from .table_clean import TableCleanConfig, TableCleanEnv
from .threading import ThreadingConfig, ThreadingEnv

TASKS: dict[str, tuple[type, type]] = {
    "box_lift": (BoxLiftEnv, BoxLiftConfig),
    "table_clean": (TableCleanEnv, TableCleanConfig),
    "drawer_insert": (DrawerInsertEnv, DrawerInsertConfig),
    "threading": (ThreadingEnv, ThreadingConfig),
    "bowl_stir": (BowlStirEnv, BowlStirConfig),
    "handover": (HandoverEnv, HandoverConfig),
    "four_arm_box": (FourArmBoxEnv, FourArmBoxConfig),
}


def task_classes(name: str) -> tuple[type, type]:
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; available tasks: {sorted(TASKS)}")
    return TASKS[name]


def make_env(name: str, config=None) -> TaskEnv:
    env_class, config_class = task_classes(name)
    return env_class(config if config is not None else config_class())


__all__ = ["EnvConfig", "TaskEnv", "TASKS", "make_env", "task_classes"]
