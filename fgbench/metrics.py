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
