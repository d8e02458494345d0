"""Detection metrics. Positive class = failure. A trajectory's score is the max of its per-step scores.

Every function returns NaN plus a reason when its metric is undefined (one class missing, no
alarms), never a made-up 0 or 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from sklearn.metrics import average_precision_score, roc_auc_score, roc_curve

NAN = float("nan")


@dataclass(frozen=True)
class Value:
    value: float
    reason: str = ""  # why it is undefined, when value is NaN


def trajectory_scores(step_scores: list[np.ndarray], upto: int | None = None, start: int = 0) -> np.ndarray:
    """Max over time of each rollout's scores (over steps start .. upto-1 when given)."""
    return np.array([np.max(s[start:upto]) if len(s[start:upto]) else -np.inf for s in step_scores],
                    dtype=np.float64)


def max_in_first_steps(step_scores: list[np.ndarray], steps: int) -> Value:
    """Fraction of rollouts whose max score falls within their first `steps` steps (first maximum
    on ties). High values mean the start of an episode, not what follows, decides the ranking."""
    if not len(step_scores):
        return Value(NAN, "no rollouts in this set")
    return Value(float(np.mean([int(np.argmax(s)) < steps for s in step_scores])))


def _two_classes(labels: np.ndarray) -> str:
    n_pos, n_neg = int(labels.sum()), int((1 - labels).sum())
    if n_pos == 0:
        return "no failures in this set"
    if n_neg == 0:
        return "no successes in this set"
    return ""


def auroc(labels, scores) -> Value:
    labels, scores = np.asarray(labels, dtype=int), np.asarray(scores, dtype=float)
    reason = _two_classes(labels)
    return Value(NAN, reason) if reason else Value(float(roc_auc_score(labels, scores)))


def auprc(labels, scores) -> Value:
    labels, scores = np.asarray(labels, dtype=int), np.asarray(scores, dtype=float)
    reason = _two_classes(labels)
    return Value(NAN, reason) if reason else Value(float(average_precision_score(labels, scores)))


def prevalence(labels) -> float:
    """Fraction of failures: the AUPRC of a detector that knows nothing."""
    labels = np.asarray(labels, dtype=int)
    return float(labels.mean()) if len(labels) else NAN


def tpr_at_fpr(labels, scores, max_fpr: float) -> Value:
    """Highest TPR of any threshold whose FPR does not exceed `max_fpr` (no interpolation)."""
    labels, scores = np.asarray(labels, dtype=int), np.asarray(scores, dtype=float)
    reason = _two_classes(labels)
    if reason:
        return Value(NAN, reason)
    fpr, tpr, _ = roc_curve(labels, scores)
    return Value(float(tpr[fpr <= max_fpr + 1e-12].max()))


def conformal_threshold(calibration_scores, alpha: float) -> Value:
    """Split-conformal threshold from successes only: the ⌈(n+1)(1-α)⌉-th smallest score.

    A fresh success then exceeds it with probability ≤ α (exchangeability). With too few
    calibration successes (n < 1/α - 1) no finite threshold guarantees that: +inf, with a reason.
    """
    s = np.sort(np.asarray(calibration_scores, dtype=float))
    n = len(s)
    if n == 0:
        return Value(NAN, "no calibration successes")
    k = math.ceil((n + 1) * (1 - alpha))
    if k > n:
        return Value(math.inf, f"{n} calibration successes are too few for alpha={alpha} (need {math.ceil(1 / alpha) - 1})")
    return Value(float(s[k - 1]))


def min_calibration_successes(alpha: float) -> int:
    """The fewest calibration successes that give `conformal_threshold` a finite value at level alpha
    (19 at alpha = 0.05): the smallest n with ⌈(n+1)(1-α)⌉ <= n. (conformal_threshold keeps its own
    formula for its message: its source is part of every cached fit's key.)"""
    n = 1
    while math.ceil((n + 1) * (1 - alpha)) > n:
        n += 1
    return n


def thresholded(labels, scores, threshold: float) -> dict[str, Value]:
    """FPR, TPR, balanced accuracy and F1 of 'alarm if score > threshold'."""
    labels, scores = np.asarray(labels, dtype=int), np.asarray(scores, dtype=float)
    alarm = scores > threshold
    pos, neg = labels == 1, labels == 0
    out = {}
    out["fpr"] = Value(float(alarm[neg].mean())) if neg.any() else Value(NAN, "no successes in this set")
    out["tpr"] = Value(float(alarm[pos].mean())) if pos.any() else Value(NAN, "no failures in this set")
    if pos.any() and neg.any():
        out["balanced_accuracy"] = Value((out["tpr"].value + 1 - out["fpr"].value) / 2)
    else:
        out["balanced_accuracy"] = Value(NAN, _two_classes(labels))
    tp, fp, fn = int((alarm & pos).sum()), int((alarm & neg).sum()), int((~alarm & pos).sum())
    out["f1"] = Value(2 * tp / (2 * tp + fp + fn)) if (2 * tp + fp + fn) else Value(NAN, "no failures and no alarms")
    return out


def first_alarm(step_scores: np.ndarray, threshold: float) -> int | None:
    idx = np.flatnonzero(np.asarray(step_scores) > threshold)
    return int(idx[0]) if len(idx) else None


def detection_times(step_scores: list[np.ndarray], labels, threshold: float) -> dict[str, Value]:
    """Mean first-alarm step (and fraction of the episode) over true positives; same for false alarms."""
    labels = np.asarray(labels, dtype=int)
    out = {}
    for name, cls in (("detection", 1), ("false_alarm", 0)):
        steps, fracs = [], []
        for s, y in zip(step_scores, labels):
            if y != cls:
                continue
            t = first_alarm(s, threshold)
            if t is not None:
                steps.append(t)
                fracs.append(t / len(s))
        what = "true positives" if cls == 1 else "false alarms"
        out[f"{name}_step"] = Value(float(np.mean(steps))) if steps else Value(NAN, f"no {what}")
        out[f"{name}_fraction"] = Value(float(np.mean(fracs))) if fracs else Value(NAN, f"no {what}")
    return out


# -- the time-varying alarm rule ----------------------------------------------------------------
BAND_FIT_FRACTION = 0.3  # of the calibration successes: the band's mean and shape (FAIL-Detect's 30 %)


@dataclass(frozen=True)
class Band:
    """A threshold per step, u_t = mean_t + width * scale_t (`upper`); steps past the calibration
    rollouts' length take their last step's threshold."""

    mean: np.ndarray
    scale: np.ndarray
    width: float
    reason: str = ""  # why the band is infinite (too few calibration successes)

    def upper(self, steps: int) -> np.ndarray:
        u = self.mean + self.width * self.scale
        return np.concatenate([u, np.full(max(0, steps - len(u)), u[-1])])[:steps] if len(u) else np.full(steps, NAN)


def _edge_padded(step_scores: list[np.ndarray]) -> np.ndarray:
    """(n, T_max): each trajectory's scores, its last score repeated to the longest length."""
    T = max(len(s) for s in step_scores)
    return np.stack([np.concatenate([s, np.full(T - len(s), s[-1])]) for s in map(np.asarray, step_scores)])


def conformal_band(step_scores: list[np.ndarray], alpha: float, rng: np.random.Generator) -> Band:
    """FAIL-Detect's time-varying conformal band (functional conformal prediction, Diquigiovanni et
    al.), from calibration successes only. A random 30 % of them give the mean curve and its
    modulation: the pointwise largest |s_t − mean_t| over the trajectories whose largest deviation
    is within the ⌈(n₁+1)(1−α)⌉-th smallest. The other 70 % give the width: the ⌈(n₂+1)(1−α)⌉-th
    smallest of max_t (s_t − mean_t) / scale_t, the finite-sample rank (FAIL-Detect's code takes
    np.quantile). A fresh success then crosses the band somewhere with probability ≤ α."""
    if not step_scores:
        return Band(np.array([]), np.array([]), NAN, "no calibration successes")
    scores = _edge_padded([np.asarray(s, dtype=float) for s in step_scores])
    order = rng.permutation(len(scores))
    n_fit = max(1, int(len(scores) * BAND_FIT_FRACTION))
    fit, cal = scores[order[:n_fit]], scores[order[n_fit:]]
    mean = fit.mean(0)
    deviation = np.abs(fit - mean)
    largest = deviation.max(1)
    k = math.ceil((n_fit + 1) * (1 - alpha))
    gamma = np.sort(largest)[k - 1] if k <= n_fit else largest.max()
    scale = deviation[largest <= gamma].max(0) + 1e-8
    k = math.ceil((len(cal) + 1) * (1 - alpha))
    if k > len(cal):
        need = math.ceil((math.ceil(1 / alpha) - 1) / (1 - BAND_FIT_FRACTION))
        return Band(mean, scale, math.inf, f"{len(scores)} calibration successes are too few for a band at "
                                           f"alpha={alpha} (need about {need})")
    width = float(np.sort(((cal - mean) / scale).max(1))[k - 1])
    return Band(mean, scale, width)


def band_alarms(step_scores: list[np.ndarray], band: Band) -> list[int | None]:
    """Each trajectory's first step whose score exceeds the band there, or None."""
    out = []
    for s in step_scores:
        s = np.asarray(s, dtype=float)
        idx = np.flatnonzero(s > band.upper(len(s)))
        out.append(int(idx[0]) if len(idx) else None)
    return out


def band_metrics(step_scores: list[np.ndarray], labels, band: Band) -> dict[str, Value]:
    """TPR, TNR, balanced accuracy and mean detection step/fraction (over detected failures) of
    'alarm when the score crosses the band'."""
    labels = np.asarray(labels, dtype=int)
    if not np.isfinite(band.width):
        return {m: Value(NAN, band.reason) for m in ("band_tpr", "band_tnr", "band_balanced_accuracy",
                                                    "band_detection_step", "band_detection_fraction")}
    first = band_alarms(step_scores, band)
    alarm = np.array([t is not None for t in first])
    pos, neg = labels == 1, labels == 0
    out = {"band_tpr": Value(float(alarm[pos].mean())) if pos.any() else Value(NAN, "no failures in this set"),
           "band_tnr": Value(float(1 - alarm[neg].mean())) if neg.any() else Value(NAN, "no successes in this set")}
    out["band_balanced_accuracy"] = (Value((out["band_tpr"].value + out["band_tnr"].value) / 2)
                                     if pos.any() and neg.any() else Value(NAN, _two_classes(labels)))
    detected = [(t, len(s)) for t, s, y in zip(first, step_scores, labels) if y == 1 and t is not None]
    out["band_detection_step"] = (Value(float(np.mean([t for t, _ in detected]))) if detected
                                  else Value(NAN, "no failure detected"))
    out["band_detection_fraction"] = (Value(float(np.mean([t / n for t, n in detected]))) if detected
                                      else Value(NAN, "no failure detected"))
    return out
