"""What a detector's figures hook (`Detector.figures`) gets from `fgbench report` and gives back.

For every task x modality cell, the report hands each detector whose class overrides `figures` a
FigureContext (its seed-0 fit as the detection protocol cached it, and the cell's rollouts) and puts
the FigureEntry list it returns on the page. Light on purpose: no torch or matplotlib at import;
`new_figure` and `save_png` import matplotlib when a figure is drawn.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fgbench.data import Rollout


@dataclass
class FigureEntry:
    """One figure of the page: drawn (file set) or not (missing says why and what makes its inputs)."""

    title: str
    file: str | None = None  # PNG name relative to the report directory
    caption: str = ""
    missing: str = ""
    notes: list[str] = field(default_factory=list)  # partial gaps (e.g. one detector's scores absent)


@dataclass
class FigureContext:
    """One cell as the report gives it to a fitted detector's `figures(context)`."""

    cell: str  # "lift / low_dim"
    slug: str  # "lift_low_dim": name files <figure>_<slug>.png
    out: Path  # the report directory: write the PNGs here, FigureEntry.file relative to it
    threshold: float  # the fitted detector's alarm threshold τ (nan when undefined)
    threshold_reason: str  # why τ is undefined ("" when it is not)
    seed: int  # the detector seed of the fit
    train: list[Rollout]  # the cell's training rollouts (successes and failures, no frames)
    test_success: Rollout | None  # the first in-domain test success, if the cache holds one
    test_failure: Rollout | None  # the first test failure in test order, if the cache holds one
    hint: str  # the command that makes missing inputs, e.g. "`fgbench run --task lift ...`"
    test_files: str = ""  # which test rollout files the cache holds (for a `missing` text)


def new_figure(width: float, height: float):
    from matplotlib.figure import Figure  # no pyplot: no global state, no display backend

    return Figure(figsize=(width, height), layout="constrained")


def save_png(fig, path: Path) -> None:
    from fgbench.cache import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
