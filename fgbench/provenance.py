"""What every result row records about how it was made: commit, versions, command, time."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import sys
from functools import lru_cache
from importlib import metadata
from pathlib import Path

from fgbench.sim import default_sim

PACKAGES = ("fgbench", "robosuite", "mujoco", "torch", "numpy", "h5py", "scikit-learn", "pandas")


def versions() -> dict[str, str]:
    """Python's and the installed packages' versions (read from their metadata: nothing is imported)
    and the rendering back-end."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["MUJOCO_GL"] = os.environ.get("MUJOCO_GL", "")
    return out


@lru_cache(maxsize=1)
def git_commit() -> str:
    """HEAD of the fgbench checkout, with '+dirty' if tracked source files differ; 'unknown' outside git.
    results/ and leaderboard.md are outputs, not code: writing them does not make a checkout dirty."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":(exclude)results", ":(exclude)leaderboard.md"], cwd=root,
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


@lru_cache(maxsize=1)
def cpu() -> str:
    """The CPU model and the instruction set torch's kernels use on it: float results (a policy's
    training above all) can differ between machines that differ in either."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    try:
        import torch

        return f"{model}; torch {torch.backends.cpu.get_cpu_capability()}"
    except ImportError:  # pragma: no cover
        return model


def provenance() -> dict:
    v = versions()
    return {
        "git_commit": git_commit(),
        "command": " ".join(["fgbench", *sys.argv[1:]]) if sys.argv and sys.argv[0].endswith("fgbench") else " ".join(sys.argv),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "python": v["python"],
        "robosuite": v["robosuite"],
        "mujoco": v["mujoco"],
        "torch": v["torch"],
        "numpy": v["numpy"],
        "cpu": cpu(),
        "sim": default_sim(),  # the control-step path asked for (rollout files record the one taken)
    }
