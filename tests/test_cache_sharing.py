"""Several runs on one cache: locks, records, verification on read, byte-identical artifacts."""

import json
import os
import socket
import subprocess
import sys
import textwrap
import threading
import time

import pandas as pd
import pytest
from typer.testing import CliRunner

from fgbench import cache
from fgbench.cli import app
from fgbench.demos import DemoConfig, demo_path, generate_demos


def _python(code: str, env_cache, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "FGBENCH_CACHE": str(env_cache)}
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs)


SLOW_MAKER = """
    import os, pathlib, sys, time
    from fgbench import cache
    path, log = os.environ["ENTRY"], os.environ["MAKES"]
    started = pathlib.Path(log).parent / f"started-{os.getpid()}"

    def make(tmp):
        with open(log, "a") as f:
            f.write(f"{os.getpid()}\\n")
        deadline = time.time() + 60  # both processes are under way, so the other one finds the lock
        while len(list(started.parent.glob("started-*"))) < 2 and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        tmp.write_text("the artifact")
        return {"made_by": os.getpid()}

    started.touch()
    cache.ensure(path, make)
    print(cache.sha256(path))
"""


def test_two_processes_make_one_artifact_once_and_both_use_it(tmp_path):
    entry, makes = tmp_path / "c" / "stage" / "a-0.json", tmp_path / "makes.log"
    env = {"ENTRY": str(entry), "MAKES": str(makes)}
    procs = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(SLOW_MAKER)], text=True,
                              env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert len(makes.read_text().split()) == 1  # made once
    assert outs[0][0] == outs[1][0] == cache.sha256(entry) + "\n"
    assert sum("waiting for" in err for _, err in outs) == 1  # the other one said whom it waited for
    meta = cache.read_meta(entry)
    assert meta["measured"]["made_by"] == int(makes.read_text()) and meta["bytes"] == len("the artifact")
    assert not cache.lock_path(entry).exists()


def test_two_runs_needing_the_same_demos_generate_them_once(tmp_path):
    code = """
        from fgbench import cache
        from fgbench.demos import DemoConfig, generate_demos
        path, _ = generate_demos(DemoConfig("lift", n=2), workers=1)
        print("RESULT", path, cache.sha256(path))
    """
    procs = [_python(code, tmp_path) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    results = [[line for line in out.splitlines() if line.startswith("RESULT")] for out, _ in outs]
    assert results[0] == results[1] and len(results[0]) == 1
    # one made them; the other waited for it (or, started late, found them made)
    assert sum("waiting for" in err for _, err in outs) <= 1
    path = results[0][0].split()[1]
    assert cache.read_meta(path)["pid"] in [p.pid for p in procs]


def _lock_owned_by(entry, owner: dict, age_s: float = 0.0):
    lock = cache.lock_path(entry)
    lock.parent.mkdir(parents=True, exist_ok=True)
    lock.write_text(json.dumps(owner))
    if age_s:
        os.utime(lock, (time.time() - age_s, time.time() - age_s))
    return lock


def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


@pytest.mark.parametrize("owner, age_s", [
    (lambda: {"host": socket.gethostname(), "pid": _dead_pid(), "started": "1"}, 0.0),
    (lambda: {"host": socket.gethostname(), "pid": os.getpid(), "started": "not this process's start"}, 0.0),
    (lambda: {"host": "another-node", "pid": 1, "started": "1"}, cache.STALE_SECONDS + 60),
], ids=["dead-pid", "reused-pid", "other-host-without-heartbeat"])
def test_a_stale_lock_is_broken_with_a_notice(tmp_path, capsys, owner, age_s):
    entry = tmp_path / "stage" / "a-0.json"
    _lock_owned_by(entry, owner(), age_s)
    cache.ensure(entry, lambda tmp: tmp.write_text("x"))
    assert entry.read_text() == "x" and "broke a stale lock" in capsys.readouterr().err
    assert not cache.lock_path(entry).exists()


def test_gc_removes_stale_locks_and_keeps_live_ones(tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path))
    dead = _lock_owned_by(tmp_path / "rollouts" / "a-0.hdf5", {"host": socket.gethostname(), "pid": _dead_pid()})
    live = _lock_owned_by(tmp_path / "rollouts" / "b-0.hdf5", {"host": socket.gethostname(), "pid": os.getpid(),
                                                                "started": cache._start_time(os.getpid())})
    (tmp_path / "rollouts" / "b-0.hdf5").write_bytes(b"being made")
    assert [e["name"] for e in cache.gc(dry_run=True)] == [dead.name] and dead.exists()
    cache.gc(older_than_days=0, now=time.time() + 10)
    assert not dead.exists() and live.exists() and (tmp_path / "rollouts" / "b-0.hdf5").exists()


def test_a_live_lock_is_waited_for(tmp_path, monkeypatch):
    monkeypatch.setattr(cache, "POLL_SECONDS", 0.05)
    entry = tmp_path / "stage" / "a-0.json"
    lock = _lock_owned_by(entry, {"host": "another-node", "pid": 1, "started": "1"})  # fresh heartbeat
    done = threading.Event()
    worker = threading.Thread(target=lambda: (cache.ensure(entry, lambda tmp: tmp.write_text("x")), done.set()))
    worker.start()
    assert not done.wait(1.0) and not entry.exists()  # still waiting
    lock.unlink()  # the other node finished (without making it, say)
    assert done.wait(10.0) and entry.read_text() == "x"
    worker.join()


@pytest.fixture
def demos(tmp_path, monkeypatch):
    monkeypatch.setenv("FGBENCH_CACHE", str(tmp_path / "cache"))
    config = DemoConfig("lift", n=2)
    path, _ = generate_demos(config, workers=1)
    assert path == demo_path(config.resolved())
    return config, path, path.read_bytes()


def _damage(path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncated":  # what a crash or a full disk leaves
        path.write_bytes(bytes(data[:5000]))
    else:  # the same size, one byte changed
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncated", "tampered"])
def test_a_damaged_entry_is_moved_aside_and_made_again_byte_for_byte(demos, capsys, how):
    config, path, original = demos
    _damage(path, how)
    capsys.readouterr()
    again, _ = generate_demos(config, workers=1)
    err = capsys.readouterr().err
    assert again == path and f"cache entry {path} is damaged" in err and "moved it aside" in err
    assert path.read_bytes() == original  # demos are deterministic: the same bytes once more
    aside = [p for p in path.parent.iterdir() if cache.DAMAGED_TAG in p.name and not p.name.endswith(cache.META_SUFFIX)]
    assert len(aside) == 1 and aside[0].stat().st_size == (5000 if how == "truncated" else len(original))
    assert [e["name"] for e in cache.gc(stage="demos", dry_run=True)] == [aside[0].name]


def test_an_entry_without_a_record_is_adopted_if_it_opens_and_moved_aside_if_not(demos, capsys):
    config, path, original = demos
    cache.meta_path(path).unlink()  # as made by fgbench before records existed
    assert cache.check(path) is None and cache.read_meta(path)["adopted"] is True
    cache.meta_path(path).unlink()
    path.write_bytes(original[:5000])
    assert "cannot be opened" in cache.check(path)
    generate_demos(config, workers=1)
    assert path.read_bytes() == original and "is damaged (cannot be opened" in capsys.readouterr().err


def test_cache_verify_finds_moves_aside_and_exits_1(demos):
    _, path, _ = demos
    runner = CliRunner()
    result = runner.invoke(app, ["cache", "verify"])
    assert result.exit_code == 0 and "1 whole, 0 damaged" in result.output
    _damage(path, "tampered")
    result = runner.invoke(app, ["cache", "verify", "--dry-run"])
    assert result.exit_code == 1 and "sha256" in result.output and path.exists()
    result = runner.invoke(app, ["cache", "verify"])
    assert result.exit_code == 1 and "0 whole, 1 damaged (moved aside)" in result.output and not path.exists()
    result = runner.invoke(app, ["cache", "ls"], env={"COLUMNS": "200"})
    assert "damaged" in result.output


UPSERTER = """
    import sys
    from pathlib import Path
    from fgbench.results import upsert_rows
    who, path = sys.argv[1], Path(sys.argv[2])
    for i in range(15):
        upsert_rows(path, [{"task": f"{who}{i}", "value": i}], key=["task"])
"""


def test_runs_sharing_a_results_table_lose_no_rows(tmp_path):
    table = tmp_path / "policies.csv"
    procs = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(UPSERTER), who, str(table)],
                              stderr=subprocess.PIPE, text=True) for who in "ab"]
    assert all(p.wait(timeout=120) == 0 for p in procs), [p.stderr.read() for p in procs]
    assert sorted(pd.read_csv(table).task) == sorted(f"{w}{i}" for w in "ab" for i in range(15))
