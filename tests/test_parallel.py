"""The local backend keeps one pool of worker processes for the whole run."""

import os

import pytest

from fgbench import parallel
from fgbench.parallel import run_parallel


def where(x: int) -> tuple[int, int, str]:
    return x + 1, os.getpid(), os.environ.get("FGBENCH_MARK", "")


def die(x: int) -> int:
    os._exit(3)  # a worker that crashes (segfault, OOM kill)


@pytest.fixture(autouse=True)
def fresh_pool():
    parallel._close_local_pool()
    yield
    parallel._close_local_pool()


def test_workers_are_reused_across_calls_and_restarted_when_their_environment_changes(monkeypatch):
    first = run_parallel(where, list(range(6)), workers=2)
    second = run_parallel(where, list(range(6)), workers=2)
    assert [r[0] for r in first] == [r[0] for r in second] == list(range(1, 7))  # input order
    assert {r[1] for r in second} <= {r[1] for r in first}  # the same processes
    assert os.getpid() not in {r[1] for r in first}
    monkeypatch.setenv("FGBENCH_MARK", "changed")  # workers read FGBENCH_* at start: new ones must see it
    third = run_parallel(where, list(range(4)), workers=2)
    assert {r[2] for r in third} == {"changed"} and not {r[1] for r in third} & {r[1] for r in first}


def test_a_crashed_worker_fails_the_call_and_the_next_call_starts_fresh_workers():
    from concurrent.futures.process import BrokenProcessPool

    with pytest.raises(BrokenProcessPool):
        run_parallel(die, [1, 2], workers=2)
    assert [r[0] for r in run_parallel(where, [1, 2, 3], workers=2)] == [2, 3, 4]
