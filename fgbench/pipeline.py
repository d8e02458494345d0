"""The stages from demonstrations to evaluated policies, each cached by content hash.

    ensure_demos  -> demos.hdf5      (scripted expert, successes only)
    ensure_policy -> policy.pt       (behaviour cloning on the demos' train split)
    evaluate_policy -> results/policies.csv rows (seeded rollouts per variant)
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from fgbench import cache
from fgbench.data import load_rollouts
from fgbench.demos import DemoConfig, add_privileged_obs, generate_demos, load_demos
from fgbench.errors import FgbenchError, SpecError
from fgbench.hdf5io import validate
from fgbench.policy import PolicyConfig, train_policy
from fgbench.provenance import cpu, provenance
from fgbench.results import COLUMN_DEFAULTS, results_dir, upsert_rows
from fgbench.rollout import CollectConfig, collect, episode_seconds
from fgbench.runlog import stage
from fgbench.taskspec import get_task

# Training defaults per modality; results/policies.csv has what they reach. Image policies add an
# auxiliary loss on the object's state (fgbench.policy, `aux_keys`): on the action loss alone their
# conv trunk does not learn to localise the object (docs/experiments.md).
# A task file's [policy.<modality>] table overrides these for its task (square's does, and says
# why), and a call or a profile overrides both.
POLICY_DEFAULTS = {
    "low_dim": dict(steps=5000, batch_size=256),
    "image": dict(steps=3000, batch_size=64, aux_keys=("object",)),
}
# What `policy_class = "bc_rnn"` changes on top of them: robomimic's BC-RNN shape (a 2-layer LSTM
# straight on the inputs, a linear action head, 10-step windows, batches of 100 windows, of 16 for
# images), with 256 LSTM units where robomimic has 400: a training step costs ~2.7x less on one CPU
# core (docs/experiments.md).
POLICY_CLASS_DEFAULTS = {
    "bc": {"low_dim": {}, "image": {}},
    "bc_rnn": {
        "low_dim": dict(hidden_dim=256, encoder_sizes=(), decoder_sizes=(), batch_size=100),
        "image": dict(hidden_dim=256, encoder_sizes=(), decoder_sizes=(), batch_size=16),
    },
}


def policy_config(task: str, modality: str, **overrides) -> PolicyConfig:
    spec = get_task(task)
    mod = spec.modality(modality)
    image_keys = tuple(f"{cam}_image" for cam in mod.cameras) if modality == "image" else ()
    action_dim = 7 * len(spec.robots)
    task_params = spec.policy.get(modality, {})
    fixed = {"task", "modality", "obs_keys", "image_keys", "action_dim", "image_size"}  # set by the task itself
    bad = sorted(set(task_params) - (set(PolicyConfig.__dataclass_fields__) - fixed))
    if bad:
        raise SpecError(f"{spec.source or task}: [policy.{modality}] has unknown key(s) {bad}; allowed: "
                        f"{sorted(set(PolicyConfig.__dataclass_fields__) - fixed)}")
    policy_class = overrides.get("policy_class", task_params.get("policy_class", "bc"))
    if policy_class not in POLICY_CLASS_DEFAULTS:
        raise SpecError(f"policy_class {policy_class!r} is not one of {tuple(POLICY_CLASS_DEFAULTS)}")
    params = {**POLICY_DEFAULTS[modality], **POLICY_CLASS_DEFAULTS[policy_class][modality], **task_params,
              **overrides}
    params = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items()}  # TOML gives lists
    return PolicyConfig(task=task, modality=modality, obs_keys=tuple(mod.obs_keys), image_keys=image_keys,
                        action_dim=action_dim, image_size=mod.image_size, **params)


DEFAULT_DEMOS = 50
SCRIPTED = COLUMN_DEFAULTS["demos_source"]  # a policy's demos_source when it learnt from fgbench's own demos


def default_demos(task: str) -> int:
    """How many demos a policy of `task` trains on when the caller does not say: the task file's
    `[demos] n`, else DEFAULT_DEMOS."""
    return int(get_task(task).demos.get("n", DEFAULT_DEMOS))


def ensure_demos(task: str, modality: str, n: int | None = None, workers: int | None = None,
                 force: bool = False) -> Path:
    """The demos file (generated if not cached); n=None: the task's default_demos. DemoConfig's
    action_noise=None takes the task file's `[demos] action_noise`."""
    n = default_demos(task) if n is None else n
    path, _ = generate_demos(DemoConfig(task, modality=modality, n=n), workers=workers, force=force)
    return path


def ensure_policy(task: str, modality: str, n_demos: int | None = None, workers: int | None = None,
                  force: bool = False, log=None, demos_file: str | Path | None = None, **overrides) -> Path:
    """Train (or find) the BC policy for (task, modality) on `n_demos` expert demos (None: the
    task's default_demos), or on every demo of a robomimic file (fgbench.dataset_import):
    `demos_file`, else the task file's `[demos] files` entry of the modality, which then also
    decides for every protocol's policy."""
    from fgbench import bundle

    config = policy_config(task, modality, **overrides)
    demos_file = demos_file or get_task(task).demos.get("files", {}).get(modality)
    if not (force or bundle.retrain_asked()):
        shipped = bundle.bundled_policy(policy_identity(task, modality, n_demos, demos_file, **overrides))
        if shipped is not None:
            return shipped
    if bundle.no_simulator():
        raise FgbenchError(f"no imported bundle has the {task}/{modality} policy this profile asks for, and "
                           f"{bundle.NO_SIM}=1 (a run on a bundle) forbids training one: the bundle was made with "
                           "another profile or policy config")
    if demos_file is not None:
        from fgbench.dataset_import import imported_demos

        imported = imported_demos(demos_file, task, modality)
        demos, n_demos = imported.path, validate(imported.path)["demos"]
        source = {"demos_source": imported.source, "demos_conversion": imported.conversion}
    else:
        n_demos = default_demos(task) if n_demos is None else n_demos
        demos = ensure_demos(task, modality, n_demos, workers=workers)
        source = {"demos_source": SCRIPTED}
    path = cache.artifact_path("policies", f"{task}-{modality}", config.hashed(), cache.file_hash(demos),
                               suffix=".pt")

    def make(tmp: Path) -> dict:
        # auxiliary targets come from the file where it has them (robomimic's image files do), else
        # from its states
        in_file = set(validate(demos)["obs_keys"])
        keys = [*config.obs_keys, *config.image_keys, *(k for k in config.aux_keys if k in in_file)]
        train, valid = load_demos(demos, keys, "train"), load_demos(demos, keys, "valid")
        add_privileged_obs(task, [*train, *valid], config.aux_keys)
        with stage(f"train policy {task}/{modality} ({config.steps} steps, {len(train)} demos)"):
            result = train_policy(config, train, valid, log=log)
        extra = {
            "demos": str(demos), "demos_hash": cache.file_hash(demos), "n_demos": n_demos, **source,
            "train_loss": result.train_loss, "valid_loss": result.valid_loss,
            # a training's floats repeat on the same CPU at the same torch thread count, not across either
            "train_threads": result.threads, "train_cpu": cpu(),
            "history": json.dumps(result.history),
        }
        # wall-clock times go in the entry's record, not the checkpoint: the same training then
        # gives the same bytes, and every rollout keyed by the checkpoint's hash stays valid
        measured = {"train_seconds": result.seconds}
        if len(result.candidates) > 1:
            selection = select_checkpoint(result, path, workers=workers, log=log)
            measured["selection_seconds"] = selection.pop("selection_seconds")
            extra.update(selection)
        result.policy.save(tmp, extra=extra)
        return measured

    return cache.ensure(path, make, force=force)


def policy_identity(task: str, modality: str, n_demos: int | None = None, demos_file: str | Path | None = None,
                    **overrides) -> str:
    """What a policy checkpoint is, named without its demos' bytes (which differ between CPUs): its
    training config and how its demos are made (the demo cache name, which holds the demo config,
    the expert's code and the render revision; or an imported file's name and hash). A bundled or
    shipped checkpoint stands in for the one `ensure_policy` would train when the identities match."""
    config = policy_config(task, modality, **overrides)
    demos_file = demos_file or get_task(task).demos.get("files", {}).get(modality)
    if demos_file is not None:
        from fgbench.dataset_import import imported_demos

        demos = imported_demos(demos_file, task, modality).source
    else:
        from fgbench.demos import demo_path

        n = default_demos(task) if n_demos is None else n_demos
        demos = demo_path(DemoConfig(task, modality=modality, n=n)).name
    return cache.config_hash("policy identity", config.hashed(), demos)


def demos_source(policy_path: Path) -> str:
    """What a policy checkpoint learnt from: SCRIPTED, or "<file name>@<hash>" of a robomimic file."""
    from fgbench.policy import load_policy

    return load_policy(policy_path).extra.get("demos_source", SCRIPTED)


def train_seconds(policy_path: Path, policy) -> float:
    """How long the checkpoint's training took (its cache record; older checkpoints kept it inside);
    NaN where neither has it (a shipped checkpoint: it was trained elsewhere)."""
    return float(cache.measured(policy_path, "train_seconds", policy.extra.get("train_seconds", float("nan"))))


SELECTION_SEED = 500_000  # checkpoint selection's rollouts: disjoint from demos, evaluation and protocols


def selection_seeds(config: PolicyConfig) -> range:
    return range(SELECTION_SEED, SELECTION_SEED + config.select_rollouts)


def select_checkpoint(result, path: Path, workers: int | None = None, log=None) -> dict:
    """Roll out each candidate checkpoint of `result` in-domain on the selection seeds and load
    the most successful into result.policy (ties: the later step). Returns what the checkpoint
    records about it (its valid_loss replaces the last step's). The candidates' files live beside
    `path` only while they are rolled out."""
    policy, config = result.policy, result.policy.config
    seeds = selection_seeds(config)
    scratch = path.parent / f".{path.stem}.candidates"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    successes = {}
    start = time.perf_counter()
    try:
        for step in sorted(result.candidates):
            policy.load_state_dict(result.candidates[step]["state_dict"])
            candidate = policy.save(scratch / f"step{step}.pt")
            rollout_config = CollectConfig(config.task, config.modality, "in_domain", n=len(seeds), seed=seeds[0],
                                           fixed_length=False, record_frames=False)
            rollouts = load_rollouts(collect(candidate, rollout_config, workers=workers, out=scratch / f"step{step}.hdf5"),
                                     with_frames=False)
            successes[step] = sum(r.success for r in rollouts)
            if log:
                log(f"checkpoint at step {step}: {successes[step]}/{len(seeds)} selection rollouts succeeded")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    best = max(successes, key=lambda step: (successes[step], step))
    policy.load_state_dict(result.candidates[best]["state_dict"])
    policy.eval()
    return {"selected_step": best, "valid_loss": result.candidates[best]["valid_loss"],
            "selection": json.dumps({str(k): v for k, v in successes.items()}),
            "selection_seeds": f"{seeds[0]}-{seeds[-1]}", "selection_seconds": time.perf_counter() - start}


def _selection_summary(extra: dict) -> tuple[object, str]:
    """(selected step, "step:successes/rollouts ..." over the candidates) of a checkpoint, or
    (None, "") for one trained without selection."""
    if "selected_step" not in extra:
        return None, ""
    counts = json.loads(extra["selection"])
    lo, hi = (int(x) for x in extra["selection_seeds"].split("-"))
    return int(extra["selected_step"]), " ".join(f"{k}:{v}/{hi - lo + 1}" for k, v in counts.items())


POLICIES_KEY = ["task", "modality", "demos_source", "policy_class", "policy_seed", "variant"]  # a row of results/policies.csv


def evaluate_policy(policy_path: Path, task: str, modality: str, variants: list[str] | None = None, n: int = 50,
                    seed: int = 0, workers: int | None = None, record_frames: bool = False) -> list[dict]:
    """Success rate over `n` seeded rollouts per variant; each variant's row is upserted into
    results/policies.csv as soon as it is measured (a long evaluation stopped midway keeps those)."""
    from fgbench.policy import load_policy

    spec = get_task(task)
    variants = variants or list(spec.variants)
    policy = load_policy(policy_path)
    if "selection_seeds" in policy.extra:  # a checkpoint chosen on these seeds is not evaluated on them
        lo, hi = (int(x) for x in policy.extra["selection_seeds"].split("-"))
        if seed <= hi and lo <= seed + n - 1:
            raise FgbenchError(f"evaluation seeds {seed}-{seed + n - 1} overlap the seeds {lo}-{hi} this "
                               "checkpoint was selected on; evaluate on other seeds")
    selected_step, selection = _selection_summary(policy.extra)
    rows = []
    for variant in variants:
        config = CollectConfig(task, modality, variant, n=n, seed=seed, fixed_length=False, record_frames=record_frames)
        path = collect(policy_path, config, workers=workers)
        rollouts = load_rollouts(path, with_frames=False)
        successes = sum(r.success for r in rollouts)
        seconds = sum(episode_seconds(path))
        steps = sum(len(r) for r in rollouts)
        row = {
            "task": task, "modality": modality, "policy_class": policy.config.policy_class,
            "policy_seed": policy.config.seed, "variant": variant, "rollouts": n, "successes": successes,
            "success_rate": round(successes / n, 4), "eval_seeds": f"{seed}-{seed + n - 1}",
            "policy_hash": cache.file_hash(policy_path), "n_demos": policy.extra.get("n_demos"),
            "demos_source": policy.extra.get("demos_source", SCRIPTED),
            "train_steps": policy.config.steps, "train_seconds": round(train_seconds(policy_path, policy), 1),
            "valid_loss": round(policy.extra.get("valid_loss", float("nan")), 5),
            "selected_step": selected_step, "selection_rollouts": selection,
            "train_threads": policy.extra.get("train_threads"), "train_cpu": policy.extra.get("train_cpu", ""),
            "rollout_steps_per_s_per_worker": round(steps / seconds, 1),
            "policy_config_hash": cache.config_hash(policy.config.hashed()),
            **provenance(),
        }
        upsert_rows(results_dir() / "policies.csv", [row], key=POLICIES_KEY)
        rows.append(row)
    return rows
