"""Scripted experts: privileged-state controllers that generate demonstrations.

robomimic's human demonstrations cannot be downloaded here, so each task has an expert that reads
object poses from robosuite's full observation (never given to the policy) and drives the arm with
OSC_POSE deltas. Only successful episodes become demonstrations.
"""

from __future__ import annotations

import importlib
import pkgutil

from fgbench.registry import Registry


def _load() -> None:
    """Import every module of this package; each registers its task's expert."""
    for info in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{info.name}")


EXPERTS = Registry("expert", loader=_load)
