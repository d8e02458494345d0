"""`fgbench leaderboard`: leaderboard.md, regenerated from the tables under results/ alone.

Nothing here computes a score: every number is read from a CSV that a protocol wrote (with its
commit, command and versions), aggregated as mean ± std over detector seeds, and set beside the
paper's printed values (fgbench/reference/paper.toml). Cells whose test pool has fewer than
MIN_CLASS_COUNT rollouts of either class are shown but never ranked; detectors that did not run
are listed with their reason instead of a score. Each protocol renders its own section
(`Protocol.section`, in the protocols' order); this module adds the header, the consistency notes,
the policies and the provenance.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import pandas as pd

from fgbench.cache import atomic_path
from fgbench.errors import FgbenchError
from fgbench.profile import SPLITS, results_name
from fgbench.protocols.base import protocols_in_order
from fgbench.results import COLUMN_DEFAULTS, read_table
from fgbench.tables import fmt, policy_count, table

SCRIPTED = COLUMN_DEFAULTS["demos_source"]


def paper_reference() -> dict:
    return tomllib.loads(resources.files("fgbench.reference").joinpath("paper.toml").read_text())


def _load(results: Path, profile: str, name: str) -> pd.DataFrame | None:
    path = results / profile / f"{name}.csv"
    if not path.exists():
        return None
    try:
        return read_table(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise FgbenchError(f"{path} is not a readable results table ({exc}); regenerate it with `fgbench run`") from exc


def _policies_section(results: Path) -> list[str]:
    out = []
    experts = results / "experts.csv"
    policies = results / "policies.csv"
    if experts.exists():
        e = pd.read_csv(experts)
        rows = [[r.task, f"{r.successes}/{r.episodes}", fmt(r.success_rate, digits=2)] for r in e.itertuples()]
        out += ["### Scripted experts (in-domain, demonstrations)", "", *table(["task", "successes", "rate"], rows), ""]
    if policies.exists():
        p = read_table(policies)
        rows = [[r.task, r.modality, r.policy_class, str(r.policy_seed), r.variant, f"{r.successes}/{r.rollouts}",
                 fmt(r.success_rate, digits=2), str(r.n_demos), r.demos_source, str(r.train_steps), _checkpoint(r),
                 fmt(r.train_seconds / 60, digits=1), f"{r.rollout_steps_per_s_per_worker:.0f}"]
                for r in p.sort_values(["task", "modality", "policy_class", "policy_seed", "variant"]).itertuples()]
        out += ["### Behaviour-cloning policies (rollouts stop at success)", "",
                "Training time and rollout speed were measured on the 2-core CPU machine that made the row, "
                "usually with other jobs running beside it.", "",
                "checkpoint: the last training step, or the step that checkpoint selection picked "
                "(its in-domain rollouts per candidate step, on seeds disjoint from these).", "",
                *table(["task", "modality", "policy", "training seed", "variant", "successes", "rate", "demos",
                        "demos from", "train steps", "checkpoint", "train min", "rollout steps/s/worker"], rows), ""]
    return (["## Experts and policies", ""] + out) if out else []


def _cells_section(frames: dict[str, pd.DataFrame], results: Path, profile: str, split: str) -> list[str]:
    """Every task file's (task, modality) cell: which protocols have rows here, the in-domain success
    of the policy checkpoints those rows were computed on (results/policies.csv, matched by file
    hash), and why a cell without detection rows has none."""
    from fgbench.data import IN_DOMAIN
    from fgbench.profile import PROFILES
    from fgbench.taskspec import TASKS, get_task

    prof = PROFILES.get(profile) if profile in PROFILES else None
    path = results / "policies.csv"
    policies = read_table(path) if path.exists() else pd.DataFrame(
        columns=["task", "modality", "variant", "policy_hash", "successes", "rollouts", "success_rate", "policy_class"])
    used: dict[tuple[str, str], set[str]] = {}
    for df in frames.values():
        for (task, modality, _), hashes in _policies_used(df).items():
            used.setdefault((task, modality), set()).update(hashes)
    names = list(frames)
    rows, targets = [], {}
    for task in TASKS.names():
        spec = get_task(task)
        targets.setdefault(spec.success_target, []).append(task)
        for modality in (m for m in ("low_dim", "image") if m in spec.modalities):
            have = [n for n, df in frames.items() if ((df.task == task) & (df.modality == modality)).any()]
            evaluated = policies[(policies.task == task) & (policies.modality == modality)
                                 & (policies.variant == IN_DOMAIN)]
            train = f"`fgbench train-policy --task {task} --modality {modality}`"
            if "detection" in have:
                by_hash = evaluated.set_index("policy_hash")
                policy = ", ".join(f"{by_hash.loc[h, 'successes']}/{by_hash.loc[h, 'rollouts']}"
                                   if h in by_hash.index else f"`{h}` not evaluated ({train} evaluates it)"
                                   for h in sorted(used.get((task, modality), ())))
                why = ""
            else:
                best = evaluated.sort_values("success_rate").iloc[-1] if len(evaluated) else None
                policy = "–" if best is None else f"best {best.successes}/{best.rollouts} ({best.policy_class})"
                if best is None:
                    why = f"no policy trained yet ({train})"
                elif best.success_rate < spec.success_target:
                    why = f"no policy reaches the in-domain success target {spec.success_target:.1f}"
                elif prof is not None and task not in prof.tasks(modality):
                    why = "not in this profile"
                else:
                    on = f" --profile {profile}" * (profile != "default") + f" --split {split}" * (split != "test")
                    why = f"not run yet (`fgbench run --task {task} --modality {modality}{on}`)"
            rows.append([task, modality, policy or "–", *("✓" if n in have else "–" for n in names), why])
    return ["## Cells", "",
            "Every task and modality of the task files. *policy*: in-domain successes of the policy checkpoints the "
            "rows were computed on, over 50 seeded rollouts (results/policies.csv, matched by file hash); a cell is "
            "scored once a policy reaches its task file's in-domain `success_target` ("
            + "; ".join(f"{', '.join(tasks)} {target:g}" for target, tasks in sorted(targets.items(), reverse=True))
            + ").", "",
            *table(["task", "modality", "policy", *names, "why no detection rows"], rows), ""]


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
                f"{task}/{modality}{f' policy seed {seed}' if seed else ''} `{'`, `'.join(sorted(hashes))}`"
                for (task, modality, seed), hashes in sorted(policies.items())))
        out.append("")
    return out


def _policies_used(df: pd.DataFrame) -> dict[tuple[str, str, int], set[str]]:
    """(task, modality, policy seed) -> hashes of the policy checkpoints whose rollouts the rows
    were computed on."""
    import json

    if "rollout_files" not in df or "task" not in df or "modality" not in df:
        return {}
    out: dict[tuple[str, str, int], set[str]] = {}
    for (task, modality, policy_seed, files), _ in df.groupby(["task", "modality", "policy_seed", "rollout_files"],
                                                              dropna=True):
        try:
            policy = json.loads(files).get("policy")
        except (TypeError, ValueError, AttributeError):
            continue
        if policy:
            out.setdefault((task, modality, int(policy_seed)), set()).add(policy)
    return out


def _bundles(frames: dict[str, pd.DataFrame]) -> list[str]:
    """The rollout bundles (fgbench.bundle: the sha256 of each manifest) the tables were computed from."""
    cells: dict[tuple[str, str], set[str]] = {}
    for df in frames.values():
        if {"task", "modality", "bundle"} <= set(df.columns):
            for (task, modality), values in df.groupby(["task", "modality"])["bundle"]:
                cells.setdefault((task, modality), set()).update(v for v in values.dropna().astype(str) if v)
    if not any(cells.values()):
        return []
    return ["Rollouts and policies from bundles (`fgbench bundle import`; the sha256 of each bundle's manifest, "
            "which hashes every file in it):", "",
            *(f"- {task}/{modality}: " + (", ".join(f"`{b}`" for b in sorted(s)) or "this machine's own rollouts")
              for (task, modality), s in sorted(cells.items())), ""]


def _demos_sources(frames: dict[str, pd.DataFrame]) -> list[str]:
    """Which demonstrations each cell's policies learnt from, as the tables' rows record it."""
    sources: dict[tuple[str, str], set[str]] = {}
    for df in frames.values():
        if {"task", "modality", "demos_source"} <= set(df.columns):
            for (task, modality), values in df.groupby(["task", "modality"])["demos_source"]:
                sources.setdefault((task, modality), set()).update(values.dropna().astype(str))
    if all(s == {SCRIPTED} for s in sources.values()):
        return ["Every policy in these tables learnt from fgbench's scripted-expert demos (`fgbench demos`).", ""]
    return ["The demos each cell's policies learnt from (fgbench's scripted expert, or a robomimic file named "
            "with the first 16 digits of its sha256):", "",
            *(f"- {task}/{modality}: {', '.join(sorted(s))}" for (task, modality), s in sorted(sources.items())), ""]


def _policy_mismatches(frames: dict[str, pd.DataFrame]) -> list[str]:
    """A warning for every cell whose tables were computed on different policy checkpoints: the
    tables of such a cell describe different robots' behaviour and do not compare."""
    used: dict[tuple[str, str], dict[str, set[str]]] = {}
    for name, df in frames.items():
        for cell, hashes in _policies_used(df).items():
            used.setdefault(cell, {})[name] = hashes
    out = []
    for (task, modality, seed), by_table in sorted(used.items()):
        if len(set().union(*by_table.values())) > 1:
            detail = "; ".join(f"`{n}` {', '.join(sorted(h))}" for n, h in by_table.items())
            which = f"{task}/{modality}" + (f" (policy seed {seed})" if seed else "")
            out.append(f"> **Note:** the {which} tables come from different policy checkpoints ({detail}); "
                       "rerun the older tables (`fgbench run --all`) before comparing them.")
    return out + ([""] if out else [])


def _thresholds(protocol, df: pd.DataFrame) -> dict[tuple, float]:
    """(task, modality, policy seed, detector, seed) -> the calibrated threshold a table's rows used
    (those rows the protocol says are the detection protocol's fit)."""
    if "metric" not in df or "seed" not in df:
        return {}
    out = {}
    for key, values in protocol.thresholds(df).groupby(["task", "modality", "policy_seed", "detector", "seed"])["value"]:
        out[key] = float(values.iloc[0])
    return out


def _fit_mismatches(frames: dict[str, pd.DataFrame]) -> list[str]:
    """A warning for every cell where two tables used different fits of the same detector and seed.
    A fit's calibrated threshold is a deterministic function of the fit (training and calibration
    rollouts, config, fit code), so tables whose thresholds disagree were not computed on the same
    fitted detector, e.g. one table was refitted after the fit code changed and another was not."""
    by_key: dict[tuple, dict[str, float]] = {}
    protocols = {p.name: p for p in protocols_in_order()}
    for name, df in frames.items():
        for key, tau in _thresholds(protocols[name], df).items():
            by_key.setdefault(key, {})[name] = tau
    stale: dict[tuple[str, str], set[str]] = {}
    for (task, modality, _, detector, seed), taus in sorted(by_key.items()):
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


def build(results: Path, profile: str, split: str = "test") -> str:
    """The leaderboard's Markdown, from results/<profile>/*.csv (results/<profile>-dev on the dev
    split) and results/{experts,policies}.csv."""
    folder = results_name(profile, split)
    on_split = "" if split == "test" else f" --split {split}"
    protocols = protocols_in_order()
    frames = {p.name: df for p in protocols if (df := _load(results, folder, p.name)) is not None}
    if "detection" not in frames:
        raise FgbenchError(f"no detection results for profile {profile!r} in {results / folder}: run "
                           f"`fgbench run --all --profile {profile}{on_split}` first (or point FGBENCH_RESULTS at them)")
    ref = paper_reference()
    lines = [
        f"# fgbench leaderboard — profile `{profile}`" + (f", {split} split" if split != "test" else ""), "",
        f"Generated by `fgbench leaderboard --profile {profile}{on_split}` from `{results / folder}`; do not edit by "
        "hand. Every number below comes from a results table written by a protocol run (see Provenance).", "",
    ]
    if split != "test":
        from fgbench.protocols.common import SEED_BASE

        lines += [f"> **The {split} split:** {SPLITS[split]}. Its test rollouts have seeds of their own "
                  f"({SEED_BASE[split]}+ instead of {SEED_BASE['test']}+); the detectors' fits and thresholds are "
                  "the test split's (the same training and calibration rollouts).", ""]
    lines += [
        "How to read it: label = task failure, a rollout's score = the max of its per-step scores; rollouts run to "
        "a fixed horizon whatever their outcome, so episode length carries no label (the `episode_length` sanity "
        "detector checks that: it must sit at 0.5). `random` is the other floor. τ is the split-conformal threshold "
        "of in-domain calibration successes (never tuned on test rollouts). Bold = best method (sanity detectors "
        "excluded) in a pool with at least 20 failures and 20 successes. The paper's values are context: it used "
        "robomimic's human demonstrations and other policies.", "",
    ]
    policies = max(policy_count(df) for df in frames.values())
    if policies > 1:
        lines += [f"Each cell has up to {policies} policies, trained on the same demos with different seeds, each "
                  "rolled out on the same seeded episodes: a score is the mean over policies of each policy's mean "
                  "over detector seeds, ± the std over policies; in brackets, the std over detector seeds within a "
                  "policy. Failure and success counts add up every policy's rollouts.", ""]
    lines += _demos_sources(frames)
    lines += _bundles(frames)
    lines += _policy_mismatches(frames)
    lines += _fit_mismatches(frames)
    lines += _cells_section(frames, results, profile, split)
    for p in protocols:
        if p.name in frames:
            lines += p.section(frames[p.name], ref, profile)
    lines += _policies_section(results)
    lines += _provenance(frames)
    return "\n".join(lines).rstrip() + "\n"


def default_output(profile: str, split: str = "test") -> Path:
    """leaderboard.md at the top of the checkout for the default profile's own results/ on the test
    split; beside the results otherwise (another profile or split, or results redirected with
    FGBENCH_RESULTS, whose leaderboard must not overwrite the committed one)."""
    from fgbench.results import results_dir

    if profile == "default" and split == "test" and results_dir() == Path("results"):
        return Path("leaderboard.md")
    return results_dir() / results_name(profile, split) / "leaderboard.md"


def write(results: Path, profile: str, out: Path, split: str = "test") -> Path:
    text = build(results, profile, split)
    with atomic_path(out) as tmp:
        Path(tmp).write_text(text)
    return out
