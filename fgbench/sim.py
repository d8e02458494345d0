"""Which control-step path environments take: fgbench's compiled step ("fast", fgbench.fastcontrol)
or robosuite's own `env.step` ("reference"). A light module: results writers record the path
without importing the simulator."""

from __future__ import annotations

import os

from fgbench.errors import FgbenchError

SIM_PATHS = ("fast", "reference")


def default_sim() -> str:
    """The control-step path environments take unless told: FGBENCH_SIM (the CLI's `--sim`), else "fast"."""
    sim = os.environ.get("FGBENCH_SIM", "").strip().lower() or "fast"
    if sim not in SIM_PATHS:
        raise FgbenchError(f"FGBENCH_SIM (--sim) {sim!r} unknown; choose from {', '.join(SIM_PATHS)}")
    return sim


def sim_key(sim: str | None = None) -> tuple:
    """What a cache key made from environments stepped on `sim` (default: default_sim()) adds:
    nothing on robosuite's own path, so artifacts made before the fast path existed keep their keys."""
    sim = default_sim() if sim is None else sim
    return () if sim == "reference" else ({"sim": sim},)
