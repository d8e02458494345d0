"""`fgbench leaderboard`: leaderboard.md, regenerated from the tables under results/ alone.

Nothing here computes a score: every number is read from a CSV that a protocol wrote (with its
commit, command and versions), aggregated as mean ± std over detector seeds, and set beside the
paper's printed values (fgbench/reference/paper.toml). Cells whose test pool has fewer than
MIN_CLASS_COUNT rollouts of either class are shown but never ranked; detectors that did not run
are listed with their reason instead of a score.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import pandas as pd

from fgbench.cache import atomic_path
from fgbench.errors import FgbenchError

SECTIONS = ("detection", "ablation", "restart", "timing")


def paper_reference() -> dict:
    return tomllib.loads(resources.files("fgbench.reference").joinpath("paper.toml").read_text())


def _is_sanity(detector: str) -> bool:
    from fgbench.detector import DETECTORS

    try:
        return DETECTORS.get(detector).traits().is_sanity
    except Exception:  # a detector whose package is not installed here: results alone decide
        return False


def _fmt(mean: float, std: float | None = None, digits: int = 3) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "–"
    text = f"{mean:.{digits}f}"
    if std is not None and not math.isnan(std):
        text += f" ± {std:.{digits}f}"
    return text


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


def _load(results: Path, profile: str, name: str) -> pd.DataFrame | None:
    path = results / profile / f"{name}.csv"
    if not path.exists():
        return None
    try:
        return pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise FgbenchError(f"{path} is not a readable results table ({exc}); regenerate it with `fgbench run`") from exc


class _Cell:
    """The rows of one task × modality of detection.csv (or ablation.csv), aggregated over seeds."""

    def __init__(self, df: pd.DataFrame, by: str = "detector"):
        self.df, self.by = df, by

    def stat(self, key: str, pool: str, metric: str) -> tuple[float, float, int]:
        v = self.df[(self.df[self.by] == key) & (self.df.pool == pool) & (self.df.metric == metric)]["value"]
        v = v.dropna()
        if v.empty:
            return math.nan, math.nan, 0
        return float(v.mean()), (float(v.std()) if len(v) > 1 else math.nan), int(len(v))

    def counts(self, pool: str) -> tuple[int, int, bool] | None:
        rows = self.df[(self.df.pool == pool) & self.df.n_fail.notna()] if "n_fail" in self.df else self.df.iloc[:0]
        if rows.empty:
            return None
        r = rows.iloc[0]
        return int(r.n_fail), int(r.n_success), bool(r.insufficient in (True, "True", 1))

    def not_run(self) -> dict[str, str]:
        """Why each detector that has no score here has none: not runnable here, or an error."""
        rows = self.df[self.df.metric.isin(["not_run", "error"])]
        return {k: ("error: " if (g.metric == "error").any() else "") + str(g.reason.iloc[0])
                for k, g in rows.groupby(self.by)}

    def keys(self) -> list[str]:
        return list(dict.fromkeys(self.df[~self.df.metric.isin(["not_run", "error", "condition_skipped"])][self.by]))


def _best(cell: _Cell, keys: list[str], pool: str, metric: str) -> str | None:
    scored = [(cell.stat(k, pool, metric)[0], k) for k in keys if not _is_sanity(k)]
    scored = [(m, k) for m, k in scored if not math.isnan(m)]
    return max(scored)[1] if scored else None


def _detection_section(df: pd.DataFrame, ref: dict) -> list[str]:
    out = ["## Detection", ""]
    cells = df[["task", "modality"]].drop_duplicates().sort_values(["modality", "task"]).values.tolist()
    out += _overview(df, cells, ref)
    for task, modality in cells:
        cell = _Cell(df[(df.task == task) & (df.modality == modality)])
        out += _detection_cell(task, modality, cell, ref.get("detection", {}).get(modality, {}).get(task, {}))
    return out


def _overview(df: pd.DataFrame, cells: list, ref: dict) -> list[str]:
    """Pooled AUROC of every detector in every cell, the paper's value in brackets."""
    detectors = list(dict.fromkeys(df[~df.metric.isin(["not_run", "error"])].detector))
    header = ["detector"] + [f"{t} / {m}" for t, m in cells]
    rows = []
    for d in detectors:
        row = [d + (" *(sanity)*" if _is_sanity(d) else "")]
        for t, m in cells:
            cell = _Cell(df[(df.task == t) & (df.modality == m)])
            mean, std, _ = cell.stat(d, "pooled", "auroc")
            paper = ref.get("detection", {}).get(m, {}).get(t, {}).get(d, {}).get("auroc")
            text = _fmt(mean, std)
            if text != "–" and _best(cell, cell.keys(), "pooled", "auroc") == d and not _insufficient(cell, "pooled"):
                text = f"**{text}**"
            if paper is not None:
                text += f" (paper {paper:.3f})"
            row.append(text)
        rows.append(row)
    return ["### Overview: pooled test-set AUROC (mean ± std over detector seeds; paper's value in brackets)", "",
            *_table(header, rows), ""]


def _insufficient(cell: _Cell, pool: str) -> bool:
    c = cell.counts(pool)
    return c is None or c[2]


def _detection_cell(task: str, modality: str, cell: _Cell, paper: dict) -> list[str]:
    out = [f"### {task} / {modality}", ""]
    counts = cell.counts("pooled")
    keys = cell.keys()
    if counts:
        n_fail, n_success, insufficient = counts
        prev = n_fail / (n_fail + n_success)
        flag = " — **insufficient: not ranked**" if insufficient else ""
        out += [f"Pooled test set: {n_fail} failures, {n_success} successes; prevalence {prev:.3f} "
                f"(= the AUPRC of a detector that knows nothing; chance AUROC 0.5){flag}.", ""]
    warmup = cell.stat(keys[0], "all", "warmup_steps")[0] if keys else math.nan
    if not math.isnan(warmup):
        out += [f"Warm-up diagnostics (not the ranking): *AUROC after warm-up* leaves the first {warmup:.0f} steps "
                f"out of each rollout's max; *max in warm-up* is the fraction of test rollouts whose max falls in "
                f"them. A large gap between the two AUROCs means the start of an episode, not what follows, "
                f"decides the score.", ""]
    best = {m: (None if _insufficient(cell, "pooled") else _best(cell, keys, "pooled", m)) for m in ("auroc", "auprc")}
    header = ["detector", "AUROC", "AUPRC", "TPR@5%FPR", "FPR@τ", "TPR@τ", "bal. acc@τ", "first alarm (frac.)",
              "prefix AUROC (median success time)", "AUROC after warm-up", "max in warm-up", "OoD-success false alarms",
              "ms/step", "paper AUROC / AUPRC"]
    rows = []
    for k in keys:
        row = [k + (" *(sanity)*" if _is_sanity(k) else "")]
        for m in ("auroc", "auprc"):
            text = _fmt(*cell.stat(k, "pooled", m)[:2])
            row.append(f"**{text}**" if best[m] == k and text != "–" else text)
        for m in ("tpr_at_fpr_5", "fpr", "tpr", "balanced_accuracy", "detection_fraction", "prefix_auroc_q50",
                  "auroc_after_warmup", "max_in_warmup_fraction", "ood_success_false_alarm_rate"):
            row.append(_fmt(cell.stat(k, "pooled", m)[0], digits=2))
        row.append(_fmt(cell.stat(k, "all", "step_latency_ms")[0], digits=2))
        p = paper.get(k)
        row.append(f"{p['auroc']:.3f} / {p['auprc']:.3f}" if p else "")
        rows.append(row)
    out += _table(header, rows) + [""]
    out += _condition_table(cell, keys)
    skipped = cell.df[cell.df.metric == "condition_skipped"].drop_duplicates("pool")
    if not skipped.empty:
        out += ["Conditions without test rollouts here:", ""]
        out += [f"- `{r.pool.removesuffix('_within')}`: {r.reason}" for r in skipped.itertuples()] + [""]
    not_run = cell.not_run()
    if not_run:
        out += ["Not run:", ""] + [f"- `{k}`: {why}" for k, why in not_run.items()] + [""]
    return out


def _condition_table(cell: _Cell, keys: list[str]) -> list[str]:
    """AUROC per failure source: its failures against in-domain successes, and within the condition."""
    pools = [p for p in dict.fromkeys(cell.df.pool) if p.endswith("_vs_in_domain") or p.endswith("_within")]
    if not pools:
        return []
    header = ["pool", "failures / successes"] + keys
    rows = []
    for pool in sorted(pools):
        c = cell.counts(pool)
        if c is None:
            continue
        n_fail, n_success, insufficient = c
        row = [pool, f"{n_fail} / {n_success}"]
        if insufficient:
            row += ["insufficient"] * len(keys)
        else:
            best = _best(cell, keys, pool, "auroc")
            for k in keys:
                text = _fmt(cell.stat(k, pool, "auroc")[0])
                row.append(f"**{text}**" if k == best and text != "–" else text)
        rows.append(row)
    return ["AUROC per failure source (`_vs_in_domain`: that condition's failures against in-domain "
            "successes; `_within`: failures against successes of the same condition). Pools with fewer "
            "than 20 of either class read *insufficient*.", "", *_table(header, rows), ""]


def _ablation_section(df: pd.DataFrame, ref: dict) -> list[str]:
    out = ["## FailGuard ablations (the paper's Table 4)", ""]
    for (task, modality), g in df.groupby(["task", "modality"], sort=True):
        cell = _Cell(g, by="ablation")
        paper = ref.get("ablation", {}).get(modality, {}).get(task, {})
        counts = cell.counts("pooled")
        out += [f"### {task} / {modality}", ""]
        if counts:
            out += [f"Same rollouts for every row: {counts[0]} failures, {counts[1]} successes.", ""]
        rows = []
        for k in cell.keys():
            p = paper.get(k)
            rows.append([k, _fmt(*cell.stat(k, "pooled", "auroc")[:2]), _fmt(*cell.stat(k, "pooled", "auprc")[:2]),
                         f"{p['auroc']:.3f} / {p['auprc']:.3f}" if p else ""])
        out += _table(["ablation", "AUROC", "AUPRC", "paper AUROC / AUPRC"], rows) + [""]
        for k, why in cell.not_run().items():
            out.append(f"- `{k}` not run: {why}")
    return out


def _metric_table(df: pd.DataFrame, index: list[str], metrics: dict[str, str]) -> list[str]:
    """One row per index combination, one column per metric (label: metric name), mean over seeds."""
    if df.empty:
        return ["(no rows)", ""]
    pivot = df[df.metric.isin(list(metrics))].pivot_table(index=index, columns="metric", values="value", aggfunc="mean")
    rows = []
    for key, row in pivot.iterrows():
        key = key if isinstance(key, tuple) else (key,)
        rows.append([*key, *(_fmt(row.get(m, math.nan), digits=3) for m in metrics)])
    return _table(index + list(metrics.values()), rows) + [""]


RESTART_METRICS = {"success_rate_no_monitor": "success, no monitor", "success_rate_with_monitor": "with monitor",
                   "improvement": "improvement", "mean_attempts": "mean attempts", "stop_rate": "stop rate",
                   "false_stop_rate": "false stops / stops", "wall_seconds": "wall s"}


def _restart_section(df: pd.DataFrame, ref: dict, profile: str) -> list[str]:
    out = ["## Restart (the paper's Table 2)", "",
           "An alarm (score > τ) stops the attempt, the scene is reset and the policy starts again, at most twice. "
           "A false stop is a stopped attempt whose unstopped replay (same seed) succeeds. `paper`: a disturbance "
           "does not recur after a reset (the headline); `strict`: every attempt draws its own. Mean over detector "
           f"seeds; every row in `results/{profile}/restart.csv`, figures in `results/{profile}/figures/`.", ""]
    out += _metric_table(df[df.pool == "all"], ["task", "modality", "detector", "setting"], RESTART_METRICS)
    paper = ref.get("restart", {})
    rows = [[t, m, f"{v['original']:.3f}", f"{v['with_restart']:.3f}"] for m, tasks in paper.items()
            for t, v in tasks.items()]
    out += ["The paper's Table 2 (FailGuard, image policies):", "",
            *_table(["task", "modality", "success, no monitor", "with monitor"], rows), ""]
    return out


def _timing_section(df: pd.DataFrame, profile: str) -> list[str]:
    out = ["## Timing (the paper's Figure 3)", "",
           "`shift`: an object displaced at a fixed step; delay = first alarm at or after it, over the rollouts "
           "that then fail. `slip`: brief action noise; the share of rollouts that still succeed whose score "
           f"returns below τ. Mean over detector seeds; figures in `results/{profile}/figures/`.", ""]
    shift = df[(df.case == "shift") & (df.pool == "failed")]
    out += _metric_table(shift, ["task", "modality", "detector"],
                         {"rollouts": "failed rollouts", "detected_fraction": "detected", "median_delay_steps":
                          "median delay (steps)", "pre_onset_alarm_fraction": "alarm before onset"})
    slip = df[(df.case == "slip") & (df.pool == "recovered")]
    if not slip.empty:
        out += _metric_table(slip, ["task", "modality", "detector"],
                             {"rollouts": "recovered rollouts", "returns_below_tau_within_n": "score back below τ"})
    return out


def _policies_section(results: Path) -> list[str]:
    out = []
    experts = results / "experts.csv"
    policies = results / "policies.csv"
    if experts.exists():
        e = pd.read_csv(experts)
        rows = [[r.task, f"{r.successes}/{r.episodes}", _fmt(r.success_rate, digits=2)] for r in e.itertuples()]
        out += ["### Scripted experts (in-domain, demonstrations)", "", *_table(["task", "successes", "rate"], rows), ""]
    if policies.exists():
        p = pd.read_csv(policies)
        rows = [[r.task, r.modality, r.variant, f"{r.successes}/{r.rollouts}", _fmt(r.success_rate, digits=2),
                 str(r.n_demos), str(r.train_steps), _checkpoint(r), f"{r.train_seconds / 60:.1f}",
                 f"{r.rollout_steps_per_s_per_worker:.0f}"]
                for r in p.sort_values(["task", "modality", "variant"]).itertuples()]
        out += ["### Behaviour-cloning policies (rollouts stop at success)", "",
                "Training time and rollout speed were measured on the 2-core CPU machine that made the row, "
                "usually with other jobs running beside it.", "",
                "checkpoint: the last training step, or the step that checkpoint selection picked "
                "(its in-domain rollouts per candidate step, on seeds disjoint from these).", "",
                *_table(["task", "modality", "variant", "successes", "rate", "demos", "train steps", "checkpoint",
                         "train min", "rollout steps/s/worker"], rows), ""]
    return (["## Experts and policies", ""] + out) if out else []


def _checkpoint(row) -> str:
    """A policies.csv row's checkpoint: "last", or "step S (selected: step:successes/n ...)"."""
    step = getattr(row, "selected_step", None)
    if step is None or pd.isna(step) or step == "":
        return "last"
    return f"step {int(step)} (selected: {row.selection_rollouts})"


def _provenance(frames: dict[str, pd.DataFrame]) -> list[str]:
    out = ["## Provenance", ""]
    for name, df in frames.items():
        cols = [c for c in ("git_commit", "command", "torch", "robosuite", "mujoco", "python") if c in df]
        if not cols:
            continue
        combos = df[cols].drop_duplicates()
        out.append(f"`{name}.csv` — {len(df)} rows from:")
        for r in combos.itertuples(index=False):
            d = dict(zip(cols, r))
            versions = ", ".join(f"{k} {d[k]}" for k in ("torch", "robosuite", "mujoco", "python") if k in d)
            out.append(f"- `{d.get('command', '?')}` at commit `{d.get('git_commit', '?')}` ({versions})")
        if "created" in df:
            out.append(f"- written {df.created.min()} … {df.created.max()}")
        policies = _policies_used(df)
        if policies:
            out.append("- policy checkpoints (file hash): " + "; ".join(
                f"{task}/{modality} `{'`, `'.join(sorted(hashes))}`" for (task, modality), hashes in sorted(policies.items())))
        out.append("")
    return out


def _policies_used(df: pd.DataFrame) -> dict[tuple[str, str], set[str]]:
    """(task, modality) -> hashes of the policy checkpoints whose rollouts the rows were computed on."""
    import json

    if "rollout_files" not in df or "task" not in df or "modality" not in df:
        return {}
    out: dict[tuple[str, str], set[str]] = {}
    for (task, modality, files), _ in df.groupby(["task", "modality", "rollout_files"], dropna=True):
        try:
            policy = json.loads(files).get("policy")
        except (TypeError, ValueError, AttributeError):
            continue
        if policy:
            out.setdefault((task, modality), set()).add(policy)
    return out


def _policy_mismatches(frames: dict[str, pd.DataFrame]) -> list[str]:
    """A warning for every cell whose tables were computed on different policy checkpoints: the
    tables of such a cell describe different robots' behaviour and do not compare."""
    used: dict[tuple[str, str], dict[str, set[str]]] = {}
    for name, df in frames.items():
        for cell, hashes in _policies_used(df).items():
            used.setdefault(cell, {})[name] = hashes
    out = []
    for (task, modality), by_table in sorted(used.items()):
        if len(set().union(*by_table.values())) > 1:
            detail = "; ".join(f"`{n}` {', '.join(sorted(h))}" for n, h in by_table.items())
            out.append(f"> **Note:** the {task}/{modality} tables come from different policy checkpoints ({detail}); "
                       "rerun the older tables (`fgbench run --all`) before comparing them.")
    return out + ([""] if out else [])


def _thresholds(name: str, df: pd.DataFrame) -> dict[tuple, float]:
    """(task, modality, detector, seed) -> the calibrated threshold a table's rows used; for the
    ablation table only its `full` rows (the default FailGuard, the same fit as detection's)."""
    if "metric" not in df or "seed" not in df:
        return {}
    rows = df[df["metric"] == "threshold"]
    if name == "ablation":
        rows = rows[rows.get("ablation") == "full"].assign(detector="failguard")
    out = {}
    for key, values in rows.groupby(["task", "modality", "detector", "seed"])["value"]:
        out[key] = float(values.iloc[0])
    return out


def _fit_mismatches(frames: dict[str, pd.DataFrame]) -> list[str]:
    """A warning for every cell where two tables used different fits of the same detector and seed.
    A fit's calibrated threshold is a deterministic function of the fit (training and calibration
    rollouts, config, fit code), so tables whose thresholds disagree were not computed on the same
    fitted detector, e.g. one table was refitted after the fit code changed and another was not."""
    by_key: dict[tuple, dict[str, float]] = {}
    for name, df in frames.items():
        for key, tau in _thresholds(name, df).items():
            by_key.setdefault(key, {})[name] = tau
    stale: dict[tuple[str, str], set[str]] = {}
    for (task, modality, detector, seed), taus in sorted(by_key.items()):
        values = list(taus.values())
        # CSV round trips keep ~15 digits; inf == inf; two NaN thresholds (no fit) agree
        same = all(math.isclose(v, values[0], rel_tol=1e-9) or (math.isnan(v) and math.isnan(values[0]))
                   for v in values)
        if not same:
            stale.setdefault((task, modality), set()).add(
                f"{detector} seed {seed}: " + ", ".join(f"`{n}` τ={v:.6g}" for n, v in taus.items()))
    out = [f"> **Note:** the {task}/{modality} tables used different fits of the same detector "
           f"({'; '.join(sorted(details))}); rerun the older tables before comparing them."
           for (task, modality), details in sorted(stale.items())]
    return out + ([""] if out else [])


def build(results: Path, profile: str) -> str:
    """The leaderboard's Markdown, from results/<profile>/*.csv and results/{experts,policies}.csv."""
    frames = {name: df for name in SECTIONS if (df := _load(results, profile, name)) is not None}
    if "detection" not in frames:
        raise FgbenchError(f"no detection results for profile {profile!r} in {results / profile}: run "
                           f"`fgbench run --all --profile {profile}` first (or point FGBENCH_RESULTS at them)")
    ref = paper_reference()
    lines = [
        f"# fgbench leaderboard — profile `{profile}`", "",
        f"Generated by `fgbench leaderboard --profile {profile}` from `{results / profile}`; do not edit by hand. "
        "Every number below comes from a results table written by a protocol run (see Provenance).", "",
        "How to read it: label = task failure, a rollout's score = the max of its per-step scores; rollouts run to "
        "a fixed horizon whatever their outcome, so episode length carries no label (the `episode_length` sanity "
        "detector checks that: it must sit at 0.5). `random` is the other floor. τ is the split-conformal threshold "
        "of in-domain calibration successes (never tuned on test rollouts). Bold = best method (sanity detectors "
        "excluded) in a pool with at least 20 failures and 20 successes. The paper's values are context: it used "
        "robomimic's human demonstrations and other policies.", "",
    ]
    lines += _policy_mismatches(frames)
    lines += _fit_mismatches(frames)
    lines += _detection_section(frames["detection"], ref)
    if "ablation" in frames:
        lines += _ablation_section(frames["ablation"], ref)
    if "restart" in frames:
        lines += _restart_section(frames["restart"], ref, profile)
    if "timing" in frames:
        lines += _timing_section(frames["timing"], profile)
    lines += _policies_section(results)
    lines += _provenance(frames)
    return "\n".join(lines).rstrip() + "\n"


def default_output(profile: str) -> Path:
    """leaderboard.md at the top of the checkout for the default profile's own results/; beside
    the results otherwise (another profile, or results redirected with FGBENCH_RESULTS, whose
    leaderboard must not overwrite the committed one)."""
    from fgbench.results import results_dir

    if profile == "default" and results_dir() == Path("results"):
        return Path("leaderboard.md")
    return results_dir() / profile / "leaderboard.md"


def write(results: Path, profile: str, out: Path) -> Path:
    text = build(results, profile)
    with atomic_path(out) as tmp:
        Path(tmp).write_text(text)
    return out
