"""FailGuard's ablations (the paper's Table 4): every ablation the detector declares
(`Detector.ablations`), on exactly the rollouts, seeds and threshold rule of the detection
protocol, beside the full method.

Each ablation is the profile's FailGuard config with one change (e.g. `noise = "laplace"`), scored
by `detection.evaluate`, so a row of ablation.csv means the same as a row of detection.csv. The
"full" row is the profile's FailGuard itself, evaluated again under this protocol's name.
"""

from __future__ import annotations

from pathlib import Path

from fgbench.errors import UnknownNameError
from fgbench.profile import Profile
from fgbench.protocols.base import Job, Protocol, register_protocol
from fgbench.protocols.common import collect_sets
from fgbench.tables import Cell, table
from fgbench.taskspec import get_task

ABLATED = "failguard"  # the detector whose paper's ablation table this protocol reproduces
FULL = "full"
ABLATION_KEY = ["task", "modality", "policy_seed", "ablation", "seed", "pool", "metric"]


def declared_ablations() -> dict[str, dict]:
    """Ablation name -> its change of the detector's config (the registry imports the detector)."""
    from fgbench.detector import get_detector

    return get_detector(ABLATED).ablations


def ablation_names() -> list[str]:
    return [FULL, *declared_ablations()]


def run_ablation(task: str, modality: str, profile: Profile, ablations: list[str] | None = None,
                 seeds: list[int] | None = None, workers: int | None = None, log=print, force: bool = False,
                 policy_seed: int = 0) -> Path:
    """Evaluate FailGuard and each of its ablations on the rollouts of the cell's policy
    `policy_seed`; upsert results/<profile>/ablation.csv."""
    from fgbench.protocols.detection import evaluate_grid
    from fgbench.provenance import provenance
    from fgbench.results import results_dir, upsert_rows

    get_task(task).modality(modality)
    names = ablations or ablation_names()
    for name in names:
        if name not in ablation_names():
            raise UnknownNameError("ablation", name, ablation_names())
    sets = collect_sets(task, modality, profile, workers=workers, policy_seed=policy_seed)
    seeds = list(range(profile.detector_seeds)) if seeds is None else seeds
    base = profile.detector_config.get(ABLATED, {})
    out = results_dir() / profile.results_name / "ablation.csv"
    prov = provenance()
    jobs, names_of_jobs = [], []
    for name in names:
        config = {**base, **declared_ablations().get(name, {})}
        variant = profile.with_overrides(detector_config={**profile.detector_config, ABLATED: config})
        jobs += [(ABLATED, seed, variant) for seed in seeds]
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
        return [Job(self.name, t, m, (ABLATED,), seeds) for t, m in profile.cells(profile.ablation_cells)]

    def run(self, job: Job, profile: Profile, workers: int | None = None, log=print, force: bool = False) -> Path:
        return run_ablation(job.task, job.modality, profile, seeds=list(job.seeds), workers=workers, log=log,
                            force=force, policy_seed=job.policy_seed, **job.options)

    def summary(self, path: Path, job: Job):
        from fgbench.results import read_table

        df = read_table(path)
        df = df[(df.task == job.task) & (df.modality == job.modality) & (df.pool == "pooled")
                & df.metric.isin(["auroc", "auprc"])]
        means = df.groupby(["ablation", "metric"])["value"].agg(["mean", "std"]).unstack("metric")
        return (f"{job.task} / {job.modality} FailGuard ablations (pooled; mean, std over seeds)  -> {path}\n"
                + means.round(3).to_string())

    def section(self, df, ref: dict, profile: str) -> list[str]:
        return _ablation_section(df, ref)

    def thresholds(self, df):
        # its `full` rows are the default FailGuard: the same fit as the detection protocol's
        rows = df[df["metric"] == "threshold"]
        return rows[rows.get("ablation") == FULL].assign(detector=ABLATED)


def _ablation_section(df, ref: dict) -> list[str]:
    out = ["## FailGuard ablations (the paper's Table 4)", ""]
    for (task, modality), g in df.groupby(["task", "modality"], sort=True):
        cell = Cell(g, by="ablation")
        paper = ref.get("ablation", {}).get(modality, {}).get(task, {})
        counts = cell.counts("pooled")
        out += [f"### {task} / {modality}", ""]
        if counts:
            out += [f"Same rollouts for every row: {counts[0]} failures, {counts[1]} successes.", ""]
        rows = []
        for k in cell.keys():
            p = paper.get(k)
            rows.append([k, cell.text(k, "pooled", "auroc"), cell.text(k, "pooled", "auprc"),
                         f"{p['auroc']:.3f} / {p['auprc']:.3f}" if p else ""])
        out += table(["ablation", "AUROC", "AUPRC", "paper AUROC / AUPRC"], rows) + [""]
        for k, why in cell.not_run().items():
            out.append(f"- `{k}` not run: {why}")
    return out
