"""FailGuard's ablations (the paper's Table 4): every switch of baselines.failguard.ABLATIONS, on
exactly the rollouts, seeds and threshold rule of the detection protocol, beside the full method.

Each ablation is the profile's FailGuard config with one change (e.g. `noise = "laplace"`), scored
by `detection.evaluate`, so a row of ablation.csv means the same as a row of detection.csv. The
"full" row is the profile's FailGuard itself, evaluated again under this protocol's name.
"""

from __future__ import annotations

from pathlib import Path

from fgbench.baselines.failguard import ABLATIONS
from fgbench.errors import UnknownNameError
from fgbench.profile import Profile
from fgbench.protocols.detection import collect_sets, evaluate_grid
from fgbench.provenance import provenance
from fgbench.results import results_dir, upsert_rows
from fgbench.taskspec import get_task

FULL = "full"
ABLATION_KEY = ["task", "modality", "ablation", "seed", "pool", "metric"]


def ablation_names() -> list[str]:
    return [FULL, *ABLATIONS]


def run_ablation(task: str, modality: str, profile: Profile, ablations: list[str] | None = None,
                 seeds: list[int] | None = None, workers: int | None = None, log=print, force: bool = False) -> Path:
    """Evaluate FailGuard and each of its ablations; upsert results/<profile>/ablation.csv."""
    get_task(task).modality(modality)
    names = ablations or ablation_names()
    for name in names:
        if name not in ablation_names():
            raise UnknownNameError("ablation", name, ablation_names())
    sets = collect_sets(task, modality, profile, workers=workers)
    seeds = list(range(profile.detector_seeds)) if seeds is None else seeds
    base = profile.detector_config.get("failguard", {})
    out = results_dir() / profile.name / "ablation.csv"
    prov = provenance()
    jobs, names_of_jobs = [], []
    for name in names:
        config = {**base, **ABLATIONS.get(name, {})}
        variant = profile.with_overrides(detector_config={**profile.detector_config, "failguard": config})
        jobs += [("failguard", seed, variant) for seed in seeds]
        names_of_jobs += [name] * len(seeds)
    for name, rows in zip(names_of_jobs, evaluate_grid(task, modality, sets, jobs, workers=workers, log=log,
                                                        force=force)):
        upsert_rows(out, [{**r, **prov, "ablation": name} for r in rows], key=ABLATION_KEY)
    return out

