"""Run independent episodes in worker processes, one thread each, with a progress bar."""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable, Sequence, TypeVar

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

T = TypeVar("T")
R = TypeVar("R")

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def default_workers() -> int:
    return int(os.environ.get("FGBENCH_WORKERS", min(2, os.cpu_count() or 1)))


def single_thread() -> None:
    """Pin this process to one thread: two workers on two cores beat two oversubscribed ones."""
    for var in THREAD_VARS:
        os.environ[var] = "1"
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


def progress_bar() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("eta"),
                    TimeRemainingColumn(), transient=False)


def run_parallel(fn: Callable[[T], R], items: Sequence[T], *, workers: int | None = None,
                 description: str = "working", rate: Callable[[R], str] | None = None) -> list[R]:
    """`[fn(x) for x in items]` in worker processes, results in input order.

    `fn` must be a module-level function (it is pickled); workers may cache heavy state (an
    environment, a policy) in module globals between items. workers=1 runs in this process.
    """
    workers = default_workers() if workers is None else workers
    results: list = [None] * len(items)
    with progress_bar() as bar:
        job = bar.add_task(description, total=len(items), rate="")
        if workers <= 1 or len(items) <= 1:
            for i, item in enumerate(items):
                results[i] = fn(item)
                bar.update(job, advance=1, rate=rate(results[i]) if rate else "")
            return results
        # spawn, not fork: MuJoCo's GL contexts and torch's thread pools do not survive a fork.
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=single_thread) as pool:
            futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
            for fut in as_completed(futures):
                i = futures[fut]
                results[i] = fut.result()
                bar.update(job, advance=1, rate=rate(results[i]) if rate else "")
    return results
