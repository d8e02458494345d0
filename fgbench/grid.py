"""The grid runner: a profile's jobs, run one after another, their errors collected.

`plan` lists the jobs (`fgbench.protocols.base.Job`): detection on the cells asked for and, for
`run --all`, every registered protocol's jobs for the profile, in the protocols' order, each once
per policy of its cell (the profile's `policy_seeds`). `run` runs each job in this process; a job
fans its own work (rollouts, fits, episodes) out to the execution backend (`fgbench.parallel`:
local worker processes or Ray), so the grid needs no scheduler of its own. A detector that raises leaves `error` rows and the grid goes on; `run` returns every such
error, for the caller to report after everything else was computed.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable

from fgbench.profile import Profile
from fgbench.protocols.base import PROTOCOLS, Job, protocols_in_order

Error = tuple[str, str, str, str, int, str]  # protocol, task, modality, detector, seed, message


def plan(profile: Profile, cells: list[tuple[str, str]], detectors: list[str] | None = None,
         seeds: list[int] | None = None, everything: bool = False) -> list[Job]:
    """Detection on `cells`; with `everything`, then every other protocol's jobs for the profile;
    each job once per policy of its cell (the profile's `policy_seeds`)."""
    chosen = tuple(detectors or profile.detectors)
    seed_list = tuple(range(profile.detector_seeds) if seeds is None else seeds)
    jobs = [Job("detection", task, modality, chosen, seed_list) for task, modality in cells]
    if everything:
        for protocol in protocols_in_order():
            if protocol.name != "detection":
                jobs += protocol.jobs(profile, detectors, seeds)
    return [replace(job, policy_seed=p) for job in jobs for p in range(profile.policy_seeds)]


def run(jobs: list[Job], profile: Profile, workers: int | None = None, force: bool = False, log=print,
        done: Callable[[Job, Path], None] | None = None) -> list[Error]:
    """Run `jobs` in order (each in its run-log stage); `done(job, table)` after each. Returns the
    `error` rows the jobs left, one per (detector, seed)."""
    from fgbench.runlog import stage

    failed: list[Error] = []
    for job in jobs:
        protocol = PROTOCOLS.get(job.protocol)
        with stage(f"{job.protocol} {job.cell}" + (f" policy {job.policy_seed}" if job.policy_seed else "")):
            path = protocol.run(job, profile, workers=workers, log=log, force=force)
        if done is not None:
            done(job, path)
        failed += [(job.protocol, job.task, job.modality, *e) for e in protocol.errors(path, job)]
    return failed
