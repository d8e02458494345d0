"""Scripted experts: privileged-state controllers that generate demonstrations.

robomimic's human demonstrations cannot be downloaded here, so each task has an expert that reads
object poses from robosuite's full observation (never given to the policy) and drives the arm with
OSC_POSE deltas. Only successful episodes become demonstrations. The expert of task T lives in
fgbench/experts/T.py and registers itself under T.
"""

from __future__ import annotations

import importlib
import pkgutil

from fgbench.registry import Registry


EXPERTS = Registry("expert")


def expert_names() -> list[str]:
    """Every task with an expert (imports all expert modules)."""
    for info in pkgutil.iter_modules(__path__):
        if info.name != "base":
            importlib.import_module(f"{__name__}.{info.name}")
    return EXPERTS.names()


def get_expert(task: str):
    """The expert class of `task`, importing only its own module."""
    try:
        importlib.import_module(f"{__name__}.{task}")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__name__}.{task}":
            raise
    return EXPERTS.get(task)
