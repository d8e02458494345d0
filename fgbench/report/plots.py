"""The report's plots of per-step test scores: ROC and PR curves, score curves over time."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fgbench.figures import new_figure as _figure
from fgbench.figures import save_png as _save
from fgbench.report.inputs import ScoreSet


def _colours(detectors: list[str]) -> dict[str, tuple]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"] if len(detectors) <= 10 else colormaps["tab20"]
    return {d: cmap(i % cmap.N) for i, d in enumerate(detectors)}


def plot_roc_pr(sets: list[ScoreSet], path: Path, title: str) -> None:
    from sklearn.metrics import auc, average_precision_score, precision_recall_curve, roc_curve

    colours = _colours([s.detector for s in sets])
    fig = _figure(11, 4.8)
    roc_ax, pr_ax = fig.subplots(1, 2)
    for s in sets:
        y, score = s.labels, s.trajectory
        style = dict(color=colours[s.detector], lw=1.6, ls="--" if s.sanity else "-")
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
        ax.set_title(f"{s.detector} (seed {s.seed})" + (" — sanity" if s.sanity else ""), fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.set_ylabel("score", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(title)
    _save(fig, path)
