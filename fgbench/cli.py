"""The `fgbench` command line."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from fgbench.errors import FgbenchError
from fgbench.protocols.base import Job

app = typer.Typer(
    help="fgbench: benchmark runtime failure detectors for robot manipulation policies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # errors are never wrapped mid-path


@app.callback()
def main(
    task_file: List[Path] = typer.Option(
        [], "--task-file", help="Extra task file (TOML, same schema as tasks/*.toml); repeatable."
    ),
    backend: Optional[str] = typer.Option(
        None, "--backend", help="Where rollouts run: local (worker processes, default) or ray (FGBENCH_BACKEND)."
    ),
    address: Optional[str] = typer.Option(
        None, "--address", help="Ray cluster to join (auto, host:port; implies --backend ray; default: a local "
                                "Ray instance) (FGBENCH_RAY_ADDRESS)."
    ),
    sim: Optional[str] = typer.Option(
        None, "--sim", help="Control step: fast (compiled OSC substeps, default) or reference (robosuite's own "
                            "env.step) (FGBENCH_SIM; a profile's `sim` key when neither is given)."
    ),
) -> None:
    from fgbench.provenance import git_commit
    from fgbench.taskspec import load_task_file

    # Result rows record the commit of the code that runs: read it now (it is cached for the
    # process), not when the first row is written, which may be after a checkout moved on.
    git_commit()
    for path in task_file:
        _guard(load_task_file, path)
    if task_file:  # worker processes load the built-in tasks afresh: tell them about these files too
        extra = [str(p.resolve()) for p in task_file]
        os.environ["FGBENCH_TASK_FILES"] = os.pathsep.join(filter(None, [os.environ.get("FGBENCH_TASK_FILES"), *extra]))
    from fgbench.parallel import set_backend

    _guard(set_backend, backend or ("ray" if address else None), address)  # neither: FGBENCH_BACKEND decides
    if sim is not None:  # an environment variable, so worker processes take the same path
        os.environ["FGBENCH_SIM"] = sim.strip().lower()
    from fgbench.sim import default_sim

    _guard(default_sim)  # an unknown path fails now, with a one-line error


def _guard(fn, *args, **kwargs):
    """Run fn, turning fgbench's input errors into a one-line message and exit code 2."""
    try:
        return fn(*args, **kwargs)
    except FgbenchError as exc:
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, markup=True)
        raise typer.Exit(2)


def _split_option():
    return typer.Option("test", "--split", help="Which seeded episodes to evaluate on: test (the results) or dev "
                                                "(seeds of its own, for choosing a detector's settings; results/"
                                                "<profile>-dev, never a result).")


def _profile(name: str, split: str = "test", **overrides):
    """The named profile on `split`, with the commands' overrides (None: the profile's own)."""
    from fgbench.profile import PROFILES

    return _guard(lambda: PROFILES.get(name).with_overrides(split=split.strip().lower(), **overrides))


# ---------------------------------------------------------------------------------------------
list_app = typer.Typer(help="List registered tasks, detectors or profiles.", no_args_is_help=True)
app.add_typer(list_app, name="list")


@list_app.command("tasks")
def list_tasks() -> None:
    """Tasks with their variants and modalities."""
    from fgbench.taskspec import TASKS

    table = Table(title="tasks")
    for col in ("task", "robosuite env", "horizon", "modalities", "variants"):
        table.add_column(col)
    for name, spec in TASKS.items():
        variants = ", ".join(v + ("*" if spec.variants[v].table5 else "") for v in spec.variants)
        table.add_row(name, spec.env_name, str(spec.horizon), ", ".join(spec.modalities), variants)
    console.print(table)
    console.print("* = one of the paper's Table 5 OoD changes; ood_all = all of them together")


@list_app.command("detectors")
def list_detectors(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Also say in full why a detector cannot run "
                                                               "(the paths it looked at and how to fetch weights)."),
) -> None:
    """Registered detectors, what they consume, and whether they can run here."""
    from fgbench.detector import DETECTORS

    table = Table(title="detectors")
    for col in ("detector", "consumes", "kind", "status"):
        table.add_column(col)
    reasons = {}
    for name, cls in _guard(DETECTORS.items):
        traits = cls.traits()  # with the class's default config
        reasons[name] = reason = cls.unavailable_reason()
        status = "ready" if reason is None else \
            "not run: pretrained weights missing" if traits.needs_pretrained_weights else "not run"
        table.add_row(name, traits.consumes, traits.kind, status)
    console.print(table)
    missing = {name: why for name, why in reasons.items() if why is not None}
    if missing and verbose:
        for name, why in missing.items():
            console.print(f"[bold]{name}[/]: {escape(why)}", highlight=False)
    elif missing:
        console.print(f"{len(missing)} cannot run here: `fgbench list detectors --verbose` says why and how to "
                      "fix it", highlight=False)


@list_app.command("profiles")
def list_profiles() -> None:
    """Run profiles (sizes of a benchmark run)."""
    from fgbench.profile import PROFILES

    table = Table(title="profiles")
    for col in ("profile", "low-dim tasks", "image tasks", "rollouts per condition", "detectors x seeds",
                "cold run --all (measured)", "description"):
        table.add_column(col)
    for name, p in PROFILES.items():
        size = f"{p.train_rollouts} train, {p.calib_rollouts} calib, {p.test_rollouts} test"
        table.add_row(name, ", ".join(p.low_dim_tasks), ", ".join(p.image_tasks) or "-", size,
                      f"{len(p.detectors)} x {p.detector_seeds}", p.measured or "not measured", p.description)
    console.print(table)


# ---------------------------------------------------------------------------------------------
@app.command("env-check")
def env_check(
    task: Optional[List[str]] = typer.Option(None, "--task", "-t", help="Only these tasks (default: all)."),
    modality: Optional[List[str]] = typer.Option(None, "--modality", "-m", help="Only these modalities."),
    steps: int = typer.Option(5, help="Zero-action steps timed per variant."),
) -> None:
    """Print versions and the rendering back-end, then build, reset and step every registered variant."""
    from fgbench.envcheck import check_variant
    from fgbench.provenance import versions
    from fgbench.taskspec import MODALITIES, TASKS

    for key, value in versions().items():
        console.print(f"{key:>14}: {value}")
    tasks = [_guard(TASKS.get, t) for t in (task or TASKS.names())]
    modalities = modality or list(MODALITIES)
    table = Table(title="variants")
    for col in ("task", "variant", "modality", "ms/step", "result"):
        table.add_column(col)
    failures = 0
    for spec in tasks:
        for variant in spec.variants:
            for mod in modalities:
                if mod not in spec.modalities:
                    continue
                r = check_variant(spec.name, variant, mod, steps=steps)
                failures += not r.ok
                table.add_row(r.task, r.variant, r.modality, f"{r.ms_per_step:.1f}",
                              "[green]ok[/]" if r.ok else f"[red]FAIL[/] {r.error}")
                console.print(f"  {r.task}/{r.variant}/{r.modality}: " + ("ok" if r.ok else f"FAIL {r.error}"),
                              highlight=False)
    console.print(table)
    if failures:
        console.print(f"[bold red]{failures} variant check(s) failed[/]")
        raise typer.Exit(1)
    console.print("[bold green]env-check passed[/]")


# ---------------------------------------------------------------------------------------------
demos_app = typer.Typer(help="Scripted-expert demonstrations (robomimic HDF5).", invoke_without_command=True)
app.add_typer(demos_app, name="demos")


@demos_app.callback()
def demos(
    ctx: typer.Context,
    task: Optional[str] = typer.Option(None, "--task", "-t", help="Task to generate demos for."),
    modality: str = typer.Option("low_dim", "--modality", "-m", help="low_dim or image."),
    n: Optional[int] = typer.Option(None, "--n", help="Number of successful demos to keep "
                                    "(default: the task file's [demos] n, else 50)."),
    out: Optional[Path] = typer.Option(None, help="Write here instead of the cache."),
    workers: Optional[int] = typer.Option(None, help="Worker processes (default: 2)."),
    force: bool = typer.Option(False, help="Regenerate even if cached."),
) -> None:
    """Generate N successful expert demos: `fgbench demos --task lift --n 50`."""
    if ctx.invoked_subcommand is not None:
        return
    if task is None:
        err_console.print("error: give --task (one of: " + ", ".join(_task_names()) + ") or a subcommand")
        raise typer.Exit(2)
    from fgbench.demos import DemoConfig, generate_demos
    from fgbench.pipeline import default_demos

    n = _guard(default_demos, task) if n is None else n
    path, stats = _guard(generate_demos, DemoConfig(task, modality=modality, n=n), workers=workers, out=out,
                         force=force)
    console.print(f"{path}  ({stats})", highlight=False)


@demos_app.command("import")
def demos_import(
    file: Path = typer.Argument(..., help="A robomimic dataset, e.g. low_dim_v15.hdf5."),
    task: Optional[str] = typer.Option(None, "--task", "-t", help="Also check that its demos fit this task's "
                                       "environment (robot, controller, control frequency, horizon)."),
    check_replay: int = typer.Option(0, "--check-replay", help="Replay the first N demos' actions from their "
                                     "recorded first states and report how far the simulated states drift "
                                     "(needs --task)."),
) -> None:
    """Validate a robomimic-layout dataset and say exactly what is missing or malformed; with
    --task, whether a policy of that task can train on it (`train-policy --demos-file`)."""
    from fgbench.dataset_import import actions_not_executed, check_fits, replay_drift
    from fgbench.hdf5io import validate

    if check_replay and task is None:
        err_console.print("error: --check-replay needs --task (the environment to replay in)")
        raise typer.Exit(2)
    summary = _guard(validate, file) if task is None else _guard(check_fits, file, task)
    for key, value in summary.items():
        console.print(f"{key:>10}: {value}", highlight=False)
    console.print("[green]valid robomimic dataset[/]" + (f"[green], fits task {task}[/]" if task else ""))
    if check_replay:
        perturbed = actions_not_executed(file)
        if perturbed:
            console.print(f"note: these demos were recorded with {perturbed}: their actions are the expert's "
                          "commands, not the perturbed ones that ran, so drift is expected", highlight=False)
        for row in _guard(replay_drift, file, task, check_replay):
            console.print(f"{row['demo']:>10}: {row['steps']} steps, qpos drift max {row['max_qpos_drift']:.2e} "
                          f"final {row['final_qpos_drift']:.2e}; success recorded {row['recorded_success']}, "
                          f"replayed {row['replayed_success']} (model: {row['model']})", highlight=False)


@demos_app.command("evaluate")
def demos_evaluate(
    task: List[str] = typer.Option(..., "--task", "-t", help="Task(s); 'all' for every task with an expert."),
    n: int = typer.Option(50, "--n", help="Seeded in-domain episodes per task."),
    workers: Optional[int] = typer.Option(None, help="Worker processes (default: 2)."),
) -> None:
    """Measure each expert's success rate over N seeded episodes; writes results/experts.csv."""
    from fgbench.demos import evaluate_expert
    from fgbench.experts import expert_names

    tasks = expert_names() if task == ["all"] else task
    for t in tasks:
        row = _guard(evaluate_expert, t, n=n, workers=workers)
        console.print(f"{t}: {row['successes']}/{row['episodes']} ({row['success_rate']:.0%})")


def _task_names() -> list[str]:
    from fgbench.taskspec import TASKS

    return TASKS.names()


@app.command("train-policy")
def train_policy(
    task: str = typer.Option(..., "--task", "-t", help="Task."),
    modality: str = typer.Option("low_dim", "--modality", "-m", help="low_dim or image."),
    demos: Optional[int] = typer.Option(None, help="Expert demos to train on (generated if not cached; "
                                        "default: the task file's [demos] n, else 50)."),
    demos_file: Optional[Path] = typer.Option(None, "--demos-file", help="Train on every demo of this robomimic "
                                              "dataset instead of the scripted expert's (checked against the task "
                                              "first; see `fgbench demos import`)."),
    steps: Optional[int] = typer.Option(None, help="Gradient steps (default per modality)."),
    policy_class: Optional[str] = typer.Option(None, "--policy-class", help="bc (MLP) or bc_rnn (robomimic's "
                                               "BC-RNN) (default: the task file's, else bc)."),
    seed: Optional[int] = typer.Option(None, help="Training seed (default 0); a profile's policy_seeds are 0..N-1."),
    evaluate: int = typer.Option(50, "--eval", help="Seeded rollouts per variant for evaluation (0 = skip)."),
    variant: Optional[List[str]] = typer.Option(None, "--variant", "-v", help="Variants to evaluate (default: all)."),
    workers: Optional[int] = typer.Option(None, help="Worker processes (default: 2)."),
    force: bool = typer.Option(False, help="Retrain even if cached."),
) -> None:
    """Train a BC policy (encoder/decoder split), checkpoint it, and evaluate it -> results/policies.csv."""
    from fgbench.pipeline import ensure_policy, evaluate_policy

    if demos is not None and demos_file is not None:
        err_console.print("error: give --demos (the scripted expert's) or --demos-file (a robomimic dataset's), not both")
        raise typer.Exit(2)
    overrides = {k: v for k, v in (("steps", steps), ("policy_class", policy_class), ("seed", seed)) if v is not None}
    path = _guard(ensure_policy, task, modality, n_demos=demos, workers=workers, force=force, demos_file=demos_file,
                  log=lambda m: console.print(f"  {m}", highlight=False), **overrides)
    console.print(f"policy: {path}", highlight=False)
    if evaluate:
        for row in _guard(evaluate_policy, path, task, modality, variants=variant, n=evaluate, workers=workers):
            console.print(f"  {row['variant']:>22}: {row['successes']}/{row['rollouts']} succeeded", highlight=False)


@app.command("collect")
def collect_cmd(
    policy: Path = typer.Option(..., "--policy", "-p", help="Policy checkpoint (from train-policy)."),
    task: str = typer.Option(..., "--task", "-t"),
    modality: str = typer.Option("low_dim", "--modality", "-m"),
    variant: str = typer.Option("in_domain", "--variant", "-v"),
    n: int = typer.Option(50, "--n", help="Rollouts."),
    seed: int = typer.Option(0, help="Rollout i uses seed + i."),
    fixed_length: bool = typer.Option(True, help="Run to the horizon after success (no length leak)."),
    frames: bool = typer.Option(True, help="Record 84x84 detector-camera frames."),
    out: Optional[Path] = typer.Option(None, help="Write here instead of the cache."),
    workers: Optional[int] = typer.Option(None, help="Worker processes (default: 2)."),
) -> None:
    """Roll a policy out and record features (h, a), frames and outcomes (robomimic-layout HDF5)."""
    from fgbench.rollout import CollectConfig, collect

    config = CollectConfig(task, modality, variant, n=n, seed=seed, fixed_length=fixed_length, record_frames=frames)
    path = _guard(collect, policy, config, workers=workers, out=out)
    console.print(str(path), highlight=False)


@app.command("run")
def run(
    task: Optional[List[str]] = typer.Option(None, "--task", "-t", help="Task(s) (default with --all: the profile's)."),
    modality: Optional[List[str]] = typer.Option(None, "--modality", "-m", help="low_dim and/or image."),
    detector: Optional[List[str]] = typer.Option(None, "--detector", "-d", help="Detector(s) (default: the profile's)."),
    all_: bool = typer.Option(False, "--all", help="Every task and modality of the profile."),
    profile: str = typer.Option("default", "--profile", "-p", help="Run size: smoke, default, paper."),
    split: str = _split_option(),
    seeds: Optional[int] = typer.Option(None, help="Detector training seeds (default: the profile's)."),
    workers: Optional[int] = typer.Option(None, help="Rollout worker processes (default: 2)."),
    force: bool = typer.Option(False, help="Re-evaluate detectors even if their results are cached."),
    bundle: Optional[Path] = typer.Option(None, "--bundle", help="Score detectors on a rollout bundle (a file "
                                          "or the folder `fgbench bundle export` wrote), without a simulator: "
                                          "the bundle's cells and profile."),
    retrain: bool = typer.Option(False, "--retrain", help="Train policies even where a bundled or shipped "
                                 "checkpoint of the same config exists (FGBENCH_RETRAIN=1)."),
) -> None:
    """Run the detection protocol: `fgbench run --task lift --detector failguard`, or the profile's grid with
    --all, or every cell of a bundle with --bundle DIR."""
    from fgbench.taskspec import MODALITIES

    if retrain:
        os.environ["FGBENCH_RETRAIN"] = "1"
    if bundle is not None:
        _run_bundle(bundle, task, modality, detector, seeds, workers, force, retrain)
        return
    prof = _profile(profile, split)
    prof.apply_sim()
    if not all_ and not task:
        err_console.print("error: give --task (one of: " + ", ".join(_task_names()) + ") or --all")
        raise typer.Exit(2)
    cells = []
    for mod in modality or (list(MODALITIES) if all_ else ["low_dim"]):
        for t in task or prof.tasks(mod):
            cells.append((t, mod))
    from fgbench import grid

    seed_list = None if seeds is None else list(range(seeds))
    jobs = _guard(grid.plan, prof, cells, detector, seed_list, everything=all_)
    start = time.perf_counter()
    with _run_log(prof.results_name):
        failed = _guard(grid.run, jobs, prof, workers=workers, force=force, log=_log, done=_show)
        if all_:
            from fgbench import leaderboard as lb
            from fgbench.results import results_dir

            board = _guard(lb.write, results_dir(), prof.name, lb.default_output(prof.name, prof.split), prof.split)
            _log(f"leaderboard -> {board}")
    _exit_if_errors(failed)
    if all_:
        console.print(f"({time.perf_counter() - start:.0f} s in all)", highlight=False)


def _run_bundle(source: Path, task, modality, detector, seeds, workers, force, retrain) -> None:
    """Detection on every cell of a bundle (or those --task/--modality pick), under the bundle's
    profile, with the simulator forbidden: what is not in the bundle is an error, not a rollout."""
    from fgbench import bundle as B, grid

    if retrain:
        err_console.print("error: --retrain and --bundle exclude each other: a bundle's rollouts belong to its policies")
        raise typer.Exit(2)
    _guard(B.import_bundles, source, log=_log)
    prof = _guard(B.bundle_profile, source)
    prof.apply_sim()
    cells = [(t, m) for t, m in _guard(B.cells_of, source) if (not task or t in task) and (not modality or m in modality)]
    if not cells:
        err_console.print(f"error: the bundle {source} has no cell of task {task} / modality {modality}")
        raise typer.Exit(2)
    os.environ[B.NO_SIM] = "1"
    seed_list = None if seeds is None else list(range(seeds))
    jobs = _guard(grid.plan, prof, cells, detector, seed_list)
    with _run_log(prof.name):
        failed = _guard(grid.run, jobs, prof, workers=workers, force=force, log=_log, done=_show)
    _exit_if_errors(failed)


def _show(job, path: Path) -> None:
    """After each job: its protocol's summary (or the table it wrote)."""
    from fgbench.protocols.base import PROTOCOLS

    shown = PROTOCOLS.get(job.protocol).summary(path, job)
    if shown is None:
        _log(f"{job.protocol} {job.cell} -> {path}")
    else:
        console.print(shown, highlight=False, soft_wrap=True)


@contextlib.contextmanager
def _run_log(profile_name: str):
    """This command's run log (fgbench.runlog): where its time went, stage by stage."""
    from fgbench import runlog
    from fgbench.results import results_dir

    path = runlog.open_log(results_dir() / profile_name / "logs", " ".join(["fgbench", *sys.argv[1:]]))
    console.print(f"run log: {path}", highlight=False)
    start = time.perf_counter()
    try:
        yield path
    finally:
        runlog.logger.info("finished after %.0f s", time.perf_counter() - start)
        runlog.close_log(path)


def _log(message: str) -> None:
    """Progress messages: on the console, and in the run log when one is open."""
    from fgbench import runlog

    console.print(message, highlight=False)
    runlog.logger.info(message)


def _exit_if_errors(failed: list[tuple]) -> None:
    """Said at the end, after everything the other detectors could compute: each error, exit 1."""
    from fgbench.runlog import logger

    if not failed:
        return
    for protocol, t, mod, det, seed, why in failed:
        logger.info("error: %s %s/%s %s seed %s: %s", protocol, t, mod, det, seed, why)
        err_console.print(f"[bold red]error[/] {protocol} {t}/{mod} {det} seed {seed}: {escape(why)}",
                          highlight=False)
    err_console.print(f"{len(failed)} detector evaluation(s) failed; their rows say `error`. Fix them and run "
                      "again: only those are recomputed.", highlight=False)
    raise typer.Exit(1)


@app.command("restart")
def restart(
    task: str = typer.Option(..., "--task", "-t", help="Task."),
    modality: str = typer.Option("low_dim", "--modality", "-m", help="low_dim or image."),
    detector: Optional[List[str]] = typer.Option(None, "--detector", "-d",
                                                 help="Monitoring detector(s) (default: the profile's restart_detectors)."),
    profile: str = typer.Option("default", "--profile", "-p", help="Run size: smoke, default, paper."),
    split: str = _split_option(),
    seeds: Optional[int] = typer.Option(None, help="Detector training seeds (default: the profile's restart_seeds)."),
    episodes: Optional[int] = typer.Option(None, help="Seeded episodes (default: 2 x the profile's test_rollouts)."),
    setting: Optional[List[str]] = typer.Option(None, "--setting", help="paper (disturbance only before the first "
                                                "restart; default) and/or strict (drawn anew every attempt)."),
    p_disturb: float = typer.Option(0.3, "--p-disturb",
                                    help="Probability of a disturbance per episode (per attempt in strict)."),
    max_restarts: int = typer.Option(2, help="Restarts allowed per episode."),
    alpha: Optional[float] = typer.Option(None, help="Conformal level of tau (default: the profile's)."),
    workers: Optional[int] = typer.Option(None, help="Worker processes (default: 2)."),
    force: bool = typer.Option(False, help="Rerun the episodes even if cached."),
) -> None:
    """Restart experiment: stop at an alarm, reset, retry (at most twice) -> results/<profile>/restart.csv."""
    prof = _profile(profile, split, alpha=alpha)
    prof.apply_sim()
    options = dict(settings=setting or ["paper"], episodes=episodes, p=p_disturb, max_restarts=max_restarts)
    # the same defaults as `run --all`, so that either command makes the same rows
    seed_list = range(seeds if seeds is not None else prof.restart_seeds)
    _run_one(Job("restart", task, modality, tuple(detector or prof.restart_detectors), tuple(seed_list), options), prof,
             workers, force)


def _run_one(job, profile, workers: int | None, force: bool = False) -> None:
    """One protocol job on one cell, from its own command: run it, show its summary, report errors."""
    from fgbench import grid

    with _run_log(profile.results_name):
        failed = _guard(grid.run, [job], profile, workers=workers, force=force, log=_log, done=_show)
    _exit_if_errors(failed)


@app.command("timing")
def timing(
    task: str = typer.Option(..., "--task", "-t", help="Task."),
    modality: str = typer.Option("low_dim", "--modality", "-m", help="low_dim or image."),
    detector: Optional[List[str]] = typer.Option(None, "--detector", "-d",
                                                 help="Detector(s) (default: the profile's)."),
    profile: str = typer.Option("default", "--profile", "-p", help="Run size: smoke, default, paper."),
    split: str = _split_option(),
    seeds: Optional[int] = typer.Option(None, help="Detector training seeds (default: the profile's)."),
    shift: str = typer.Option("displace_object", help="The task's disturbance injected as the OoD shift."),
    slip: str = typer.Option("action_noise", help="The task's action-noise disturbance used as the transient slip "
                                                 "('' to skip)."),
    n: Optional[int] = typer.Option(None, "--n", help="Rollouts per case (default: the profile's test_rollouts)."),
    recover_within: int = typer.Option(20, help="Steps after the slip within which the score should settle below tau."),
    alpha: Optional[float] = typer.Option(None, help="Conformal level of tau (default: the profile's)."),
    workers: Optional[int] = typer.Option(None, help="Worker processes (default: 2)."),
) -> None:
    """Timing: detection delay after an injected OoD shift, recovery after a slip -> results/<profile>/timing.csv."""
    prof = _profile(profile, split, alpha=alpha)
    prof.apply_sim()
    options = dict(shift=shift, slip=slip or None, n=n, within=recover_within)
    seed_list = range(seeds if seeds is not None else prof.detector_seeds)
    _run_one(Job("timing", task, modality, tuple(detector or prof.detectors), tuple(seed_list), options), prof,
             workers)


@app.command("ablate")
def ablate(
    task: str = typer.Option(..., "--task", "-t", help="Task, e.g. square."),
    modality: str = typer.Option("low_dim", "--modality", "-m", help="low_dim or image."),
    detector: str = typer.Option("failguard", "--detector", "-d", help="Whose ablations: failguard (the paper's "
                                 "Table 4) or another detector that declares some (failguard_plus)."),
    ablation: Optional[List[str]] = typer.Option(None, "--ablation", "-a", help="Ablation(s) (default: all the "
                                                 "detector declares)."),
    profile: str = typer.Option("default", "--profile", "-p", help="Run size: smoke, default, paper."),
    split: str = _split_option(),
    seeds: Optional[int] = typer.Option(None, help="Detector training seeds (default: the profile's)."),
    workers: Optional[int] = typer.Option(None, help="Rollout worker processes (default: 2)."),
    force: bool = typer.Option(False, help="Re-evaluate even if cached."),
) -> None:
    """A detector's ablations (FailGuard's Table 4 by default) on identical rollouts -> results/<profile>/ablation.csv."""
    prof = _profile(profile, split)
    prof.apply_sim()
    seed_list = range(seeds if seeds is not None else prof.detector_seeds)
    _run_one(Job("ablation", task, modality, (detector,), tuple(seed_list), dict(ablations=ablation)), prof,
             workers, force)


cache_app = typer.Typer(help="Inspect or prune the artifact cache (FGBENCH_CACHE, default .fgbench_cache).",
                        no_args_is_help=True)
app.add_typer(cache_app, name="cache")


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024


@cache_app.command("ls")
def cache_ls(
    stage: Optional[str] = typer.Option(None, help="Only this stage (demos, policies, rollouts, detections, ...)."),
    files: bool = typer.Option(False, "--files", help="One line per artifact instead of per stage."),
) -> None:
    """What the cache holds, per stage (entries, size, unfinished writes, damaged entries moved
    aside, entries being made now)."""
    from fgbench import cache

    found = cache.entries(stage)
    table = Table(title=f"cache {cache.cache_root()}")
    if files:
        for col in ("stage", "artifact", "size"):
            table.add_column(col)
        for e in found:
            state = " (unfinished)" if e["partial"] else " (damaged, moved aside)" if e["damaged"] else \
                " (being made)" if e["locked"] else ""
            table.add_row(e["stage"], e["name"] + state, _size(e["bytes"]))
    else:
        for col in ("stage", "entries", "size", "unfinished", "damaged", "being made"):
            table.add_column(col)
        for st in dict.fromkeys(e["stage"] for e in found):
            mine = [e for e in found if e["stage"] == st]
            table.add_row(st, str(len(mine)), _size(sum(e["bytes"] for e in mine)),
                          *(str(sum(e[k] for e in mine)) for k in ("partial", "damaged", "locked")))
    console.print(table)


@cache_app.command("verify")
def cache_verify(
    stage: Optional[str] = typer.Option(None, help="Only this stage."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Report damaged entries, move nothing."),
) -> None:
    """Check every entry against its recorded size and sha256 (or, for entries made before records
    existed, that it opens); damaged ones are moved aside for the next run to make again. Exits 1
    when any was damaged."""
    from fgbench import cache

    checked = [e for e in cache.entries(stage) if not (e["partial"] or e["damaged"] or e["locked"])
               and e["path"].is_file()]
    damaged = cache.verify(stage, dry_run=dry_run)
    for e in damaged:
        console.print(f"damaged: {e['stage']}/{e['name']}: {e['problem']}", highlight=False)
    verb = "found" if dry_run else "moved aside"
    console.print(f"verified {len(checked)} entries: {len(checked) - len(damaged)} whole, {len(damaged)} damaged "
                  f"({verb})", highlight=False)
    if damaged:
        raise typer.Exit(1)


@cache_app.command("gc")
def cache_gc(
    older_than: Optional[float] = typer.Option(None, "--older-than", help="Also delete artifacts older than DAYS."),
    stage: Optional[str] = typer.Option(None, help="Only this stage."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Show what would go, delete nothing."),
) -> None:
    """Delete unfinished writes and damaged entries moved aside (and, with --older-than, old
    artifacts); the next run recomputes what it needs."""
    from fgbench import cache

    removed = cache.gc(older_than_days=older_than, stage=stage, dry_run=dry_run)
    verb = "would delete" if dry_run else "deleted"
    console.print(f"{verb} {len(removed)} artifact(s), {_size(sum(e['bytes'] for e in removed))}", highlight=False)


bundle_app = typer.Typer(help="Rollout bundles: a cell's policies and rollouts in one verified file.",
                         no_args_is_help=True)
app.add_typer(bundle_app, name="bundle")


@bundle_app.command("export")
def bundle_export(
    out: Path = typer.Argument(..., help="Folder to write one <task>-<modality>.fgbundle.h5 per cell into."),
    profile: str = typer.Option("default", "--profile", "-p", help="The profile whose rollouts to bundle."),
    cell: Optional[List[str]] = typer.Option(None, "--cell", help="task/modality (repeatable; default: every "
                                             "cell of the profile)."),
    workers: Optional[int] = typer.Option(None, help="Worker processes for anything not yet cached (default: 2)."),
) -> None:
    """Bundle a profile's policies and detection rollouts (trained or collected first where missing)."""
    from fgbench import bundle as B
    from fgbench.profile import PROFILES, Profile
    from fgbench.taskspec import MODALITIES

    prof = _guard(PROFILES.get, profile)
    prof.apply_sim()
    cells = _guard(Profile.cells, tuple(cell)) if cell else [(t, m) for m in MODALITIES for t in prof.tasks(m)]
    _guard(B.export_bundles, prof, cells, out, workers=workers, log=_log)


@bundle_app.command("ship")
def bundle_ship(
    profile: str = typer.Option("default", "--profile", "-p", help="The profile whose policies to ship."),
    cell: Optional[List[str]] = typer.Option(None, "--cell", help="task/modality (repeatable; default: every "
                                             "cell of the profile)."),
    out: Optional[Path] = typer.Option(None, help="Folder (default: the repository's policies/)."),
    workers: Optional[int] = typer.Option(None, help="Worker processes for anything not yet cached (default: 2)."),
) -> None:
    """Copy a profile's policy checkpoints into policies/ with their identities, for committing: a fresh
    clone's `run` then skips demos and training wherever a checkpoint's identity matches (--retrain trains)."""
    from fgbench import bundle as B
    from fgbench.profile import PROFILES, Profile
    from fgbench.taskspec import MODALITIES

    prof = _guard(PROFILES.get, profile)
    prof.apply_sim()
    cells = _guard(Profile.cells, tuple(cell)) if cell else [(t, m) for m in MODALITIES for t in prof.tasks(m)]
    _guard(B.ship_policies, prof, cells, out or B.SHIPPED, workers=workers, log=_log)


@bundle_app.command("import")
def bundle_import(
    source: Path = typer.Argument(..., help="A bundle file, or the folder `fgbench bundle export` wrote."),
) -> None:
    """Verify a bundle (every hash; nothing is written unless all pass) and place it in the cache."""
    from fgbench import bundle as B

    _guard(B.import_bundles, source, log=_log)


@app.command("leaderboard")
def leaderboard(
    profile: str = typer.Option("default", "--profile", "-p", help="Whose results: results/<profile>/."),
    split: str = _split_option(),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Markdown file to write (default: leaderboard.md "
                                       "for the default profile, results/<profile>/leaderboard.md for others)."),
) -> None:
    """Regenerate leaderboard.md from the tables under results/ (FGBENCH_RESULTS) alone."""
    from fgbench import leaderboard as lb
    from fgbench.results import results_dir

    path = _guard(lb.write, results_dir(), profile, out or _guard(lb.default_output, profile, split), split)
    console.print(f"wrote {path}", highlight=False)


@app.command("bench")
def bench(
    quick: bool = typer.Option(False, "--quick", help="Small sizes: about 2 minutes instead of about 8 (2-core machine)."),
    select: Optional[str] = typer.Option(None, "-k", help="Only benchmarks matching this pytest -k expression."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="CSV to write (default: results/bench.csv)."),
) -> None:
    """Performance figures (detector latency, monitoring overhead, rollout throughput, rendering, training,
    scaling), each against its baseline measured in the same run -> results/bench.csv."""
    from fgbench.bench import load_line, run_bench, table

    path, rows, rc = _guard(run_bench, quick=quick, select=select, out=out)
    console.print(table(rows))
    console.print(load_line(rows), highlight=False)
    console.print(f"wrote {path}", highlight=False)
    if rc != 0:
        err_console.print(f"[bold red]some benchmarks failed[/] (pytest exit code {rc}); their rows say so")
        raise typer.Exit(1)


@app.command("report")
def report(
    profile: str = typer.Option("default", "--profile", "-p", help="Whose results: smoke, default, paper."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Directory for index.html and the PNGs "
                                       "(default: results/<profile>/report)."),
) -> None:
    """Figures (ROC/PR, score curves, FailGuard t-SNE and noise shell) and an HTML page with the tables, from
    results/ and what the cache already holds (nothing is recollected or refitted)."""
    from fgbench.report import build_report

    result = _guard(build_report, profile, out=out, log=lambda m: console.print(m, highlight=False))
    console.print(f"wrote {result.index} ({len(result.drawn)} figures, {len(result.missing)} not drawn)",
                  highlight=False)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
