"""The `fgbench` command line."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from fgbench.errors import FgbenchError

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
) -> None:
    from fgbench.taskspec import load_task_file

    for path in task_file:
        _guard(load_task_file, path)


def _guard(fn, *args, **kwargs):
    """Run fn, turning fgbench's input errors into a one-line message and exit code 2."""
    try:
        return fn(*args, **kwargs)
    except FgbenchError as exc:
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, markup=True)
        raise typer.Exit(2)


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
def list_detectors() -> None:
    """Registered detectors, what they consume, and whether they can run here."""
    from fgbench.detector import DETECTORS

    table = Table(title="detectors")
    for col in ("detector", "consumes", "kind", "status"):
        table.add_column(col)
    for name, cls in _guard(DETECTORS.items):
        kind = "sanity" if cls.is_sanity else ("oracle" if cls.needs_failures else "method")
        reason = cls.unavailable_reason()
        table.add_row(name, cls.consumes, kind, "ready" if reason is None else f"not run: {reason}")
    console.print(table)


@list_app.command("profiles")
def list_profiles() -> None:
    """Run profiles (sizes of a benchmark run)."""
    from fgbench.profile import PROFILES

    table = Table(title="profiles")
    for col in ("profile", "low-dim tasks", "image tasks", "detector seeds", "description"):
        table.add_column(col)
    for name, p in PROFILES.items():
        table.add_row(name, ", ".join(p.low_dim_tasks), ", ".join(p.image_tasks) or "-", str(p.detector_seeds),
                      p.description)
    console.print(table)


# ---------------------------------------------------------------------------------------------
@app.command("env-check")
def env_check(
    task: Optional[List[str]] = typer.Option(None, "--task", "-t", help="Only these tasks (default: all)."),
    modality: Optional[List[str]] = typer.Option(None, "--modality", "-m", help="Only these modalities."),
    steps: int = typer.Option(5, help="Zero-action steps timed per variant."),
) -> None:
    """Print versions and the rendering back-end, then build, reset and step every registered variant."""
    from fgbench.envcheck import check_variant, versions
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
# Commands that later issues build. Until then they say so and fail, rather than pretend.
def _not_built(command: str, what: str) -> None:
    err_console.print(f"[bold yellow]fgbench {command} is not built yet[/]: {what}", highlight=False)
    raise typer.Exit(3)


@app.command("demos", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def demos() -> None:
    """Generate scripted-expert demonstrations (robomimic HDF5) or validate a robomimic dataset. [not built yet]"""
    _not_built("demos", "scripted experts and robomimic HDF5 I/O (demonstrations and policies issue).")


@app.command("train-policy", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def train_policy() -> None:
    """Train a behaviour-cloning policy with an encoder/decoder split. [not built yet]"""
    _not_built("train-policy", "BC policies (demonstrations and policies issue).")


@app.command("collect", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def collect() -> None:
    """Roll a policy out and record features (h, a), frames and outcomes. [not built yet]"""
    _not_built("collect", "rollout collection (demonstrations and policies issue).")


@app.command("run", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def run() -> None:
    """Run the detection protocol for a task/detector, or the whole grid with --all. [not built yet]"""
    _not_built("run", "the detection protocol (FailGuard issue) and the full grid (run --all issue).")


@app.command("leaderboard", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def leaderboard() -> None:
    """Regenerate leaderboard.md from results/. [not built yet]"""
    _not_built("leaderboard", "tables from results/ (run --all issue).")


@app.command("report", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def report() -> None:
    """Plots and the report from results/. [not built yet]"""
    _not_built("report", "plots (run --all issue).")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
