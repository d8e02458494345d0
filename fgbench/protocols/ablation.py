"""Ablations: every ablation a detector declares (`Detector.ablations`: FailGuard's are the
paper's Table 4, failguard_plus's switch off one of its ingredients each), on exactly the rollouts,
seeds and threshold rule of the detection protocol, beside the full method.

Each ablation is the profile's config of the detector with one change (e.g. `noise = "laplace"`),
scored by `detection.evaluate`, so a row of ablation.csv means the same as a row of detection.csv.
The "full" row is the profile's detector itself, evaluated again under this protocol's name.
"""

from __future__ import annotations

from pathlib import Path

from fgbench.errors import FgbenchError, UnknownNameError
from fgbench.profile import Profile
from fgbench.protocols.base import Job, Protocol, register_protocol
from fgbench.protocols.common import collect_sets
from fgbench.tables import Cell, table
from fgbench.taskspec import get_task

ABLATED = "failguard"  # the detector ablated where none is named: the paper's Table 4
FULL = "full"
ABLATION_KEY = ["task", "modality", "policy_seed", "detector", "ablation", "seed", "pool", "metric"]


def declared_ablations(detector: str = ABLATED) -> dict[str, dict]:
    """Ablation name -> its change of the detector's config (the registry imports the detector)."""
    from fgbench.detector import get_detector

    return get_detector(detector).ablations


def ablation_names(detector: str = ABLATED) -> list[str]:
    return [FULL, *declared_ablations(detector)]


def run_ablation(task: str, modality: str, profile: Profile, ablations: list[str] | None = None,
                 seeds: list[int] | None = None, workers: int | None = None, log=print, force: bool = False,
                 policy_seed: int = 0, detector: str = ABLATED) -> Path:
    """Evaluate `detector` and each of its ablations on the rollouts of the cell's policy
    `policy_seed`; upsert results/<profile>/ablation.csv."""
    from fgbench.protocols.detection import evaluate_grid
    from fgbench.provenance import provenance
    from fgbench.results import results_dir, upsert_rows

    get_task(task).modality(modality)
    known = ablation_names(detector)
    if len(known) == 1:
        raise FgbenchError(f"detector {detector!r} declares no ablations (its `ablations` is empty); "
                           "ablate one that does, e.g. failguard or failguard_plus")
    names = ablations or known
    for name in names:
        if name not in known:
            raise UnknownNameError(f"ablation of {detector}", name, known)
    sets = collect_sets(task, modality, profile, workers=workers, policy_seed=policy_seed)
    seeds = list(range(profile.detector_seeds)) if seeds is None else seeds
    base = profile.detector_config.get(detector, {})
    out = results_dir() / profile.results_name / "ablation.csv"
    prov = provenance()
    jobs, names_of_jobs = [], []
    for name in names:
        config = {**base, **declared_ablations(detector).get(name, {})}
        variant = profile.with_overrides(detector_config={**profile.detector_config, detector: config})
        jobs += [(detector, seed, variant) for seed in seeds]
        names_of_jobs += [name] * len(seeds)
    for name, rows in zip(names_of_jobs, evaluate_grid(task, modality, sets, jobs, workers=workers, log=log,
                                                        force=force)):
        upsert_rows(out, [{**r, **prov, "ablation": name} for r in rows], key=ABLATION_KEY)
    return out


@register_protocol
class Ablation(Protocol):
    name = "ablation"
    result_key = ABLATION_KEY
    order = 10

    def jobs(self, profile: Profile, detectors: list[str] | None = None, seeds: list[int] | None = None) -> list[Job]:
        seeds = tuple(range(profile.ablation_seeds))  # its own seed count, whatever the command line's
        return [Job(self.name, t, m, (d,), seeds) for t, m in profile.cells(profile.ablation_cells)
                for d in profile.ablation_detectors]

    def run(self, job: Job, profile: Profile, workers: int | None = None, log=print, force: bool = False) -> Path:
        (detector,) = job.detectors
        return run_ablation(job.task, job.modality, profile, seeds=list(job.seeds), workers=workers, log=log,
                            force=force, policy_seed=job.policy_seed, detector=detector, **job.options)

    def summary(self, path: Path, job: Job):
        from fgbench.results import read_table

        df = read_table(path)
        (detector,) = job.detectors
        df = df[(df.task == job.task) & (df.modality == job.modality) & (df.pool == "pooled")
                & (df.detector == detector) & df.metric.isin(["auroc", "auprc"])]
        means = df.groupby(["ablation", "metric"])["value"].agg(["mean", "std"]).unstack("metric")
        return (f"{job.task} / {job.modality} {detector} ablations (pooled; mean, std over seeds)  -> {path}\n"
                + means.round(3).to_string())

    def section(self, df, ref: dict, profile: str) -> list[str]:
        return _ablation_section(df, ref)

    def thresholds(self, df):
        # its `full` rows are the profile's detector: the same fit as the detection protocol's
        rows = df[df["metric"] == "threshold"]
        return rows[rows.get("ablation") == FULL]


def _ablation_section(df, ref: dict) -> list[str]:
    out = []
    detectors = sorted(set(df.detector), key=lambda d: (d != ABLATED, d))  # the paper's table first
    for detector in detectors:
        paper_table = detector == ABLATED
        out += ["## FailGuard ablations (the paper's Table 4)" if paper_table else
                f"## {detector} ablations (each row switches one ingredient off)", ""]
        for (task, modality), g in df[df.detector == detector].groupby(["task", "modality"], sort=True):
            cell = Cell(g, by="ablation")
            paper = ref.get("ablation", {}).get(modality, {}).get(task, {}) if paper_table else {}
            counts = cell.counts("pooled")
            out += [f"### {task} / {modality}", ""]
            if counts:
                out += [f"Same rollouts for every row: {counts[0]} failures, {counts[1]} successes.", ""]
            rows = []
            for k in cell.keys():
                p = paper.get(k)
                rows.append([k, cell.text(k, "pooled", "auroc"), cell.text(k, "pooled", "auprc")]
                            + ([f"{p['auroc']:.3f} / {p['auprc']:.3f}" if p else ""] if paper_table else []))
            out += table(["ablation", "AUROC", "AUPRC"] + (["paper AUROC / AUPRC"] if paper_table else []), rows) + [""]
            for k, why in cell.not_run().items():
                out.append(f"- `{k}` not run: {why}")
    return out
