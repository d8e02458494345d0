"""`fgbench report`: figures and one HTML page, from results/<profile>/ and what the cache already holds.

Figures (PNG, beside index.html):
    roc_pr_<task>_<modality>.png      ROC and PR curves of every detector on the pooled test set
    scores_<task>_<modality>.png      per-step scores over time, successes vs failures, with τ
and each detector's own, drawn by its `figures` hook (fgbench.figures) from its lowest seed's fit:
    tsne_<task>_<modality>.png        FailGuard: the paper's Figure 5, t-SNE of its embeddings e of
                                      every window of one test success and one test failure
    noise_shell_<task>_<modality>.png FailGuard: the paper's Figure 7, a training success's
                                      standardised features f⁺ and their trajectory-noise negatives f⁻

Nothing here collects a rollout or fits a detector. Every input is found by the key its protocol
stored it under: the per-step test scores of a results row by its rollout-file hashes
(`common.scores_path`), rollout files by their content hash, a fitted detector by the key
`calibrated_detector` caches it under. A figure whose inputs are not in the cache is not drawn;
the page says which command makes them. The tables are the leaderboard's (fgbench.leaderboard).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from fgbench import cache
from fgbench.cache import atomic_path
from fgbench.errors import FgbenchError
from fgbench.figures import FigureContext, FigureEntry
from fgbench.report.inputs import ScoreSet, _run_hint, detector_pickle, find_rollout_file, load_scores
from fgbench.report.page import _markdown_html, _page, _slug
from fgbench.report.plots import plot_roc_pr, plot_score_curves
from fgbench.tables import is_sanity


@dataclass
class Report:
    out: Path
    index: Path
    figures: dict[str, list[FigureEntry]]  # section ("lift / low_dim", ...) -> its figures

    @property
    def drawn(self) -> list[Path]:
        return [self.out / f.file for fs in self.figures.values() for f in fs if f.file]

    @property
    def missing(self) -> list[FigureEntry]:
        return [f for fs in self.figures.values() for f in fs if not f.file]


def _pooled_counts(df: pd.DataFrame, detector: str, seed: int) -> tuple[int, int] | None:
    r = df[(df.detector == detector) & (df.seed == seed) & (df.pool == "pooled") & (df.metric == "auroc")]
    if r.empty or "n_fail" not in r or pd.isna(r.n_fail.iloc[0]):
        return None
    return int(r.n_fail.iloc[0]), int(r.n_success.iloc[0])


def _csv_value(df: pd.DataFrame, detector: str, seed: int, metric: str, pool: str = "pooled") -> float:
    r = df[(df.detector == detector) & (df.seed == seed) & (df.pool == pool) & (df.metric == metric)]["value"]
    return float(r.iloc[0]) if len(r) else math.nan


def _cell_score_sets(df: pd.DataFrame, task: str, modality: str, profile: str) -> tuple[list[ScoreSet], list[str]]:
    """One ScoreSet per scored detector (its lowest seed with a score file), and notes on the rest."""
    from sklearn.metrics import roc_auc_score

    sets, notes = [], []
    scored = df[df.metric == "auroc"]
    for detector in dict.fromkeys(scored.detector):
        rows = scored[scored.detector == detector].drop_duplicates("seed").sort_values("seed")
        why = []
        for _, row in rows.iterrows():
            s, reason = load_scores(row)
            if s is None:
                why.append(f"seed {row.seed}: {reason}")
                continue
            counts = _pooled_counts(df, detector, s.seed)
            if counts is not None and counts != (int(s.labels.sum()), int(len(s.labels) - s.labels.sum())):
                why.append(f"seed {s.seed}: {s.path} holds {len(s.labels)} rollouts, not the results row's "
                           f"{counts[0]} failures + {counts[1]} successes")
                continue
            csv_auroc = _csv_value(df, detector, s.seed, "auroc")
            if len(set(s.labels)) == 2 and np.isfinite(csv_auroc):
                ours = roc_auc_score(s.labels, s.trajectory)
                if abs(ours - csv_auroc) > 1e-6:
                    why.append(f"seed {s.seed}: {s.path} gives AUROC {ours:.4f}, detection.csv {csv_auroc:.4f} "
                               "(a stale score file)")
                    continue
            s.sanity = is_sanity(detector, df)
            sets.append(s)
            break
        else:
            notes.append(f"`{detector}` left out ({'; '.join(why)}): "
                         f"run {_run_hint(task, modality, detector, profile, force=True)} to write its score file")
    return sets, notes


def _not_run_notes(df: pd.DataFrame) -> list[str]:
    rows = df[df.metric == "not_run"].drop_duplicates("detector")
    return [f"`{r.detector}` did not run: {r.reason}" for r in rows.itertuples()]


def _curve_figures(df: pd.DataFrame, task: str, modality: str, profile: str, out: Path) -> list[FigureEntry]:
    cell = f"{task} / {modality}"
    roc = FigureEntry(f"{cell}: ROC and precision-recall curves")
    curves = FigureEntry(f"{cell}: scores over time")
    sets, notes = _cell_score_sets(df, task, modality, profile)
    notes = (notes if sets else []) + _not_run_notes(df)  # with no score file at all, one reason says it
    roc.notes = notes  # once per cell: they hold for both figures
    if not sets:
        why = (f"no score file of any detector of this cell is in the cache ({cache.cache_root()}): run "
               f"{_run_hint(task, modality, None, profile, force=True)} (`--force` re-evaluates rows that are "
               "already cached, and refits)")
        roc.missing = curves.missing = why
        return [roc, curves]
    if len({tuple(sorted(json.loads(r).items())) for r in df.rollout_files.dropna().unique()}) > 1:
        notes.append("the detectors of this cell were not all evaluated on the same rollout files "
                     "(see rollout_files in detection.csv)")
    y = sets[0].labels
    n_fail, n_success = int(y.sum()), int(len(y) - y.sum())
    seeds = ", ".join(f"{s.detector} {s.seed}" for s in sets if s.seed != 0)
    seed_text = "seed 0 of every detector" + (f" (except: {seeds})" if seeds else "")
    if n_fail and n_success:
        roc.file = f"roc_pr_{_slug(task, modality)}.png"
        plot_roc_pr(sets, out / roc.file, f"{cell}: pooled test set, {n_fail} failures / {n_success} successes")
        roc.caption = (f"Pooled test set of {cell} ({n_fail} failures, {n_success} successes); a rollout's score is "
                       f"the max of its per-step scores; label = task failure. Curves of {seed_text}, from the "
                       "per-step score files the detection protocol saved; the legend's AUROC/AUPRC are those of "
                       "the curve (they equal the seed's rows in detection.csv; the tables give mean ± std over "
                       "seeds). Dotted: chance (ROC) and the prevalence floor (PR). Dashed: sanity detectors.")
    else:
        roc.missing = f"the pooled test set has {n_fail} failures and {n_success} successes: no curve is defined"
    curves.file = f"scores_{_slug(task, modality)}.png"
    plot_score_curves(sets, out / curves.file, f"{cell}: per-step scores, successes vs failures")
    no_tau = [s.detector for s in sets if not np.isfinite(s.threshold)]
    curves.caption = (f"Per-step test scores of {cell} over the episode: mean (line) ± one standard deviation "
                      f"(band) over the test successes and over the test failures; dashed: the alarm threshold τ "
                      f"(split conformal on calibration successes)"
                      + (f"; τ is undefined (too few calibration successes for level α) for: {', '.join(no_tau)}"
                         if no_tau else "") + f". {seed_text[0].upper() + seed_text[1:]}.")
    return [roc, curves]


def _detector_figures(df: pd.DataFrame, task: str, modality: str, profile: str, alpha: float,
                      out: Path) -> list[FigureEntry]:
    """The figures of every detector of the cell whose class has a `figures` hook, from its lowest
    seed's cached fit; where the fit or the training rollouts are not cached, one entry saying so
    and which command makes them."""
    from fgbench.detector import Detector, get_detector
    from fgbench.protocols.common import load_detector_payload
    from fgbench.data import load_rollouts

    cell, slug = f"{task} / {modality}", _slug(task, modality)
    entries = []
    for detector in dict.fromkeys(df.detector):
        try:
            cls = get_detector(detector)
        except FgbenchError:  # in the results but not installed here
            continue
        if cls.figures is Detector.figures:
            continue
        missing = FigureEntry(f"{cell}: the figures of {detector}")
        rows = df[(df.detector == detector) & (df.metric == "auroc") & (df.pool == "pooled")].sort_values("seed")
        hint = _run_hint(task, modality, detector, profile)
        if rows.empty:
            not_run = df[(df.detector == detector) & (df.metric == "not_run")]
            missing.missing = (f"{detector} did not run here: {not_run.reason.iloc[0]}" if len(not_run)
                               else f"{detector} has no results in this cell: run {hint} first")
            entries.append(missing)
            continue
        row = rows.iloc[0]
        seed, files = int(row.seed), json.loads(row.rollout_files)
        config = json.loads(row.detector_config) if isinstance(row.detector_config, str) else {}

        def rollouts(key: str):
            path = find_rollout_file(task, modality, files[key]) if key in files else None
            return load_rollouts(path, with_frames=False) if path else None

        pickle_path = detector_pickle(task, modality, detector, seed, files, config, alpha)
        train = rollouts("train") if pickle_path.exists() else None
        if train is None:
            missing.missing = (
                f"the fitted {detector} (seed {seed}) of these rollouts is not in the cache under the current code "
                f"({pickle_path} does not exist)" if not pickle_path.exists() else
                f"the training rollouts of this cell (file hash {files.get('train')}) are not in the cache "
                f"({cache.cache_root() / 'rollouts'})") + f": run {hint} first"
            entries.append(missing)
            continue
        success = failure = None
        for key in [k for k in files if k.startswith("test/")]:
            test = rollouts(key)
            if test is None:
                continue
            if success is None and key == "test/in_domain":
                success = next((r for r in test if r.success), None)
            if failure is None:
                failure = next((r for r in test if not r.success), None)
        present = ""
        if success is None or failure is None:
            keys = [k for k in files if k.startswith("test/") and find_rollout_file(task, modality, files[k])]
            present = f"test files present: {keys or 'none'} (in {cache.cache_root() / 'rollouts'})"
        payload = load_detector_payload(pickle_path)
        context = FigureContext(cell, slug, out, float(payload["threshold"]), payload.get("reason") or "", seed,
                                train, success, failure, hint, present)
        entries += payload["detector"].figures(context)
    return entries


def _protocol_figures(results: Path, profile: str, out: Path) -> list[FigureEntry]:
    """The figures the protocols' runs drew (restart episodes, timing bands), as each protocol lists them."""
    from fgbench.protocols.base import protocols_in_order

    folder = results / profile / "figures"
    if not folder.is_dir():
        return []
    return [FigureEntry(png.stem, file=os.path.relpath(png, out), caption=caption)
            for protocol in protocols_in_order() for png, caption in protocol.figures(folder)]


def default_output(profile: str) -> Path:
    from fgbench.results import results_dir

    return results_dir() / profile / "report"


def build_report(profile: str = "default", out: Path | None = None, results: Path | None = None,
                 log=print) -> Report:
    """Draw every figure whose inputs are cached, and write index.html (figures + leaderboard tables)."""
    from fgbench import leaderboard as lb
    from fgbench.profile import PROFILES
    from fgbench.results import results_dir

    results = results_dir() if results is None else Path(results)
    csv = results / profile / "detection.csv"
    if not csv.exists():
        raise FgbenchError(f"no detection results for profile {profile!r}: {csv} does not exist; run "
                           f"`fgbench run --all --profile {profile}` (or `fgbench run --task <task> --profile "
                           f"{profile}`) first, or point FGBENCH_RESULTS at the results")
    df = lb._load(results, profile, "detection")
    need = {"task", "modality", "detector", "seed", "pool", "metric", "value", "rollout_files"}
    if not need <= set(df.columns):
        raise FgbenchError(f"{csv} lacks the columns {sorted(need - set(df.columns))}; regenerate it with "
                           f"`fgbench run --profile {profile}`")
    alpha = PROFILES.get(profile).alpha
    out = default_output(profile) if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict[str, list[FigureEntry]] = {}
    cells = df[["task", "modality"]].drop_duplicates().sort_values(["modality", "task"]).values.tolist()
    for task, modality in cells:
        cell_df = df[(df.task == task) & (df.modality == modality)]
        log(f"report: {task} / {modality}")
        entries = _curve_figures(cell_df, task, modality, profile, out)
        entries += _detector_figures(cell_df, task, modality, profile, alpha, out)
        figures[f"{task} / {modality}"] = entries
    protocol = _protocol_figures(results, profile, out)
    if protocol:
        figures["Restart and timing figures"] = protocol
    tables = _markdown_html(lb.build(results, profile))
    index = out / "index.html"
    with atomic_path(index) as tmp:
        Path(tmp).write_text(_page(profile, results, figures, tables))
    report = Report(out, index, figures)
    for f in report.missing:
        log(f"report: not drawn: {f.title}: {f.missing}")
    return report
