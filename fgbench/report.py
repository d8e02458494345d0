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
(`detection.scores_path`), rollout files by their content hash, a fitted detector by the key
`calibrated_detector` caches it under. A figure whose inputs are not in the cache is not drawn;
the page says which command makes them. The tables are the leaderboard's (fgbench.leaderboard).
"""

from __future__ import annotations

import html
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
from fgbench.figures import new_figure as _figure
from fgbench.figures import save_png as _save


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


@dataclass
class ScoreSet:
    """The per-step test scores of one evaluation (one detector, one seed), as evaluate() saved them."""

    detector: str
    seed: int
    scores: list[np.ndarray]
    success: np.ndarray
    condition: np.ndarray
    threshold: float
    path: Path

    @property
    def labels(self) -> np.ndarray:  # 1 = failure, the positive class
        return (~self.success.astype(bool)).astype(int)

    @property
    def trajectory(self) -> np.ndarray:
        from fgbench.metrics import trajectory_scores

        return trajectory_scores(self.scores)


# ----------------------------------------------------------------------------------------------
# Finding what the protocols stored


def _run_hint(task: str, modality: str, detector: str | None, profile: str, force: bool = False) -> str:
    cmd = f"fgbench run --task {task} --modality {modality}"
    if detector:
        cmd += f" --detector {detector}"
    if profile != "default":
        cmd += f" --profile {profile}"
    return f"`{cmd}{' --force' if force else ''}`"


def load_scores(row: pd.Series) -> tuple[ScoreSet | None, str]:
    """The score file of one detection.csv row (its task, modality, detector, seed, rollout_files),
    or None and why not."""
    from fgbench.protocols.detection import scores_path

    files = json.loads(row["rollout_files"])
    path = scores_path(row["task"], row["modality"], row["detector"], int(row["seed"]), files)
    if not path.exists():
        return None, f"no score file {path}"
    with np.load(path) as z:
        n = len(z["success"])
        return ScoreSet(str(row["detector"]), int(row["seed"]), [z[f"scores_{i}"] for i in range(n)],
                        z["success"].astype(bool), z["condition"].astype(str), float(z["threshold"]), path), ""


def find_rollout_file(task: str, modality: str, file_hash: str) -> Path | None:
    """The cached rollout file with this content hash (as recorded in a results row), if any."""
    folder = cache.cache_root() / "rollouts"
    if not folder.is_dir():
        return None
    for path in sorted(folder.glob(f"{task}-{modality}-*.hdf5")):
        if cache.file_hash(path) == file_hash:
            return path
    return None


def detector_pickle(task: str, modality: str, detector: str, seed: int, files: dict, config: dict,
                    alpha: float) -> Path:
    """Where `detection.calibrated_detector` caches the fitted detector of these rollouts."""
    from fgbench.protocols.detection import detector_path

    return detector_path(task, modality, detector, seed, files, config, alpha)


# ----------------------------------------------------------------------------------------------
# Plots


def _colours(detectors: list[str]) -> dict[str, tuple]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"] if len(detectors) <= 10 else colormaps["tab20"]
    return {d: cmap(i % cmap.N) for i, d in enumerate(detectors)}


def _is_sanity(detector: str) -> bool:
    from fgbench.leaderboard import _is_sanity as sanity

    return sanity(detector)


def plot_roc_pr(sets: list[ScoreSet], path: Path, title: str) -> None:
    from sklearn.metrics import auc, average_precision_score, precision_recall_curve, roc_curve

    colours = _colours([s.detector for s in sets])
    fig = _figure(11, 4.8)
    roc_ax, pr_ax = fig.subplots(1, 2)
    for s in sets:
        y, score = s.labels, s.trajectory
        style = dict(color=colours[s.detector], lw=1.6, ls="--" if _is_sanity(s.detector) else "-")
        fpr, tpr, _ = roc_curve(y, score)
        roc_ax.plot(fpr, tpr, label=f"{s.detector} ({auc(fpr, tpr):.3f})", **style)
        precision, recall, _ = precision_recall_curve(y, score)
        pr_ax.step(recall, precision, where="post", label=f"{s.detector} ({average_precision_score(y, score):.3f})",
                   **style)
    roc_ax.plot([0, 1], [0, 1], color="grey", lw=1, ls=":", label="chance (0.5)")
    prevalence = float(sets[0].labels.mean())
    pr_ax.axhline(prevalence, color="grey", lw=1, ls=":", label=f"prevalence ({prevalence:.3f})")
    roc_ax.set(xlabel="false-positive rate (successes alarmed)", ylabel="true-positive rate (failures caught)",
               title="ROC (legend: AUROC)", xlim=(0, 1), ylim=(0, 1.01))
    pr_ax.set(xlabel="recall", ylabel="precision", title="precision-recall (legend: AUPRC)", xlim=(0, 1),
              ylim=(0, 1.01))
    for ax in (roc_ax, pr_ax):
        ax.legend(fontsize=7, loc="lower right" if ax is roc_ax else "upper right")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    _save(fig, path)


def _stack(scores: list[np.ndarray]) -> np.ndarray:
    longest = max(len(s) for s in scores)
    out = np.full((len(scores), longest), np.nan)
    for i, s in enumerate(scores):
        out[i, : len(s)] = s
    return out


def plot_score_curves(sets: list[ScoreSet], path: Path, title: str) -> None:
    n = len(sets)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig = _figure(4.2 * cols, 3.0 * rows)
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, s in zip(axes, sets):
        for label, mask, colour in (("successes", s.success, "tab:blue"), ("failures", ~s.success, "tab:red")):
            chosen = [sc for sc, m in zip(s.scores, mask) if m]
            if not chosen:
                continue
            m = _stack(chosen)
            with np.errstate(all="ignore"):
                mean, std = np.nanmean(m, 0), np.nanstd(m, 0)
            t = np.arange(len(mean))
            ax.plot(t, mean, color=colour, lw=1.4, label=f"{label} (n={len(chosen)})")
            ax.fill_between(t, mean - std, mean + std, color=colour, alpha=0.2, lw=0)
        if np.isfinite(s.threshold):
            ax.axhline(s.threshold, color="black", lw=1, ls="--", label="τ")
        ax.set_title(f"{s.detector} (seed {s.seed})" + (" — sanity" if _is_sanity(s.detector) else ""), fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.set_ylabel("score", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(title)
    _save(fig, path)


# ----------------------------------------------------------------------------------------------
# Figures of one task x modality cell


def _slug(*parts: str) -> str:
    return "_".join(str(p).replace("/", "-").replace(" ", "-") for p in parts)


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
    from fgbench.protocols.detection import load_detector_payload
    from fgbench.rollout import load_rollouts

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
    folder = results / profile / "figures"
    entries = []
    for png in sorted(folder.glob("*.png")) if folder.is_dir() else []:
        kind = png.stem.split("_")[0]
        command = {"restart": "fgbench restart", "timing": "fgbench timing"}.get(kind, "a protocol run")
        entries.append(FigureEntry(png.stem, file=os.path.relpath(png, out),
                                   caption=f"`{png.name}`, drawn by `{command}` (see the {kind} tables below)."))
    return entries


# ----------------------------------------------------------------------------------------------
# The page


def _markdown_html(text: str) -> str:
    """The leaderboard's Markdown as HTML (raw HTML in it is escaped), headings one level down."""
    from markdown_it import MarkdownIt

    md = MarkdownIt("commonmark", {"html": False}).enable("table")
    tokens = md.parse(text)
    for t in tokens:
        if t.type in ("heading_open", "heading_close"):
            t.tag = f"h{min(6, int(t.tag[1]) + 1)}"
    return md.renderer.render(tokens, md.options, {})


def _inline(text: str) -> str:
    """Escape, then `code` spans."""
    parts = html.escape(text).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1250px; margin: 1.5em auto; padding: 0 1em; color: #222; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #444; max-width: 1100px; }
.missing { background: #fff4e5; border-left: 4px solid #f0a030; padding: 0.5em 0.8em; }
.notes { font-size: 0.85em; color: #555; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.6em 0; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: left; } th { background: #f3f3f3; }
code { background: #f4f4f4; padding: 0 2px; }
"""

IMAGES_SCRIPT = """
window.addEventListener("load", function () {
  var images = Array.prototype.slice.call(document.images);
  document.body.dataset.imagesTotal = images.length;
  document.body.dataset.imagesLoaded = images.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
});
"""


def _figure_html(f: FigureEntry) -> list[str]:
    out = [f"<h4>{_inline(f.title)}</h4>"]
    if f.file:
        out += [f'<figure><img src="{html.escape(Path(f.file).as_posix())}" alt="{html.escape(f.title)}">',
                f"<figcaption>{_inline(f.caption)}</figcaption></figure>"]
    else:
        out.append(f'<p class="missing">Not drawn: {_inline(f.missing)}</p>')
    if f.notes:
        out.append('<ul class="notes">' + "".join(f"<li>{_inline(n)}</li>" for n in f.notes) + "</ul>")
    return out


def _page(profile: str, results: Path, figures: dict[str, list[FigureEntry]], tables: str) -> str:
    n_img = sum(1 for fs in figures.values() for f in fs if f.file)
    missing = [f for fs in figures.values() for f in fs if not f.file]
    body = [f"<h1>fgbench report — profile <code>{html.escape(profile)}</code></h1>",
            f"<p>Generated by <code>fgbench report --profile {html.escape(profile)}</code> from "
            f"<code>{html.escape(str(results / profile))}</code> and the artifact cache "
            f"<code>{html.escape(str(cache.cache_root()))}</code>. Figures are drawn from the score files, rollouts "
            "and fitted detectors the protocols cached for exactly the rollout files named in each results row; "
            "nothing is recollected or refitted. Tables: the leaderboard, from the results tables alone.</p>",
            f"<p>{n_img} figures drawn, {len(missing)} not drawn (each says why).</p>",
            "<nav><ul>" + "".join(f'<li><a href="#{_slug("s", s)}">{html.escape(s)}</a></li>' for s in figures)
            + '<li><a href="#tables">Tables</a></li></ul></nav>']
    for section, fs in figures.items():
        body.append(f'<section id="{_slug("s", section)}"><h2>{html.escape(section)}</h2>')
        for f in fs:
            body += _figure_html(f)
        body.append("</section>")
    body.append(f'<section id="tables">{tables}</section>')  # the leaderboard's own title heads it
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>fgbench report — {html.escape(profile)}</title><style>{STYLE}</style></head>\n"
            f'<body data-images-total="{n_img}" data-images-loaded="0">\n' + "\n".join(body)
            + f"\n<script>{IMAGES_SCRIPT}</script>\n</body></html>\n")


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
