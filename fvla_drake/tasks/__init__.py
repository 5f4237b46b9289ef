"""The five contact-rich tasks of the paper, by name. See docs/tasks.md."""

from __future__ import annotations

import importlib

TASK_MODULES = {
    "press_bottle": ("fvla_drake.tasks.press_bottle", "PressBottle"),
    "clean_vase": ("fvla_drake.tasks.clean_vase", "CleanVase"),
    "clean_board": ("fvla_drake.tasks.clean_board", "CleanBoard"),
    "retrieve_plate": ("fvla_drake.tasks.retrieve_plate", "RetrievePlate"),
    "assemble_gears": ("fvla_drake.tasks.assemble_gears", "AssembleGears"),
}
TASK_NAMES = tuple(TASK_MODULES)


def get_task(name: str):
    """The task object of that name; ValueError naming the known tasks otherwise."""
    if name not in TASK_MODULES:
        raise ValueError(f"unknown task '{name}'; known tasks: {', '.join(TASK_NAMES)}")
    module, cls = TASK_MODULES[name]
    return getattr(importlib.import_module(module), cls)()
