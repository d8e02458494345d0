"""The Ray backend of run_parallel, on a local Ray instance: same results, in the same order, as
the local backend, for a pure function and for a real stage (rollout collection); clear errors
when Ray is missing or the cluster cannot be reached."""

import os
import socket
import sys

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fgbench import parallel
from fgbench.errors import FgbenchError, SpecError
from fgbench.parallel import get_backend, run_parallel, set_backend

_CALLS = {"n": 0}  # per worker process: how many items this process has run


def square_in_worker(x: int) -> tuple[int, int, int, str]:
    """A pure result plus where it ran: pid, items run by that process so far, OMP_NUM_THREADS."""
    _CALLS["n"] += 1
    return x * x, os.getpid(), _CALLS["n"], os.environ.get("OMP_NUM_THREADS", "")


def fail_on_three(x: int) -> int:
    if x == 3:
        raise SpecError(f"item {x} is bad")
    return x


@pytest.fixture(scope="module")
def local_ray():
    import ray

    # Ray workers import a task's function by module name; this module's helpers live in tests/
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": {"PYTHONPATH": path}})
    yield ray
    ray.shutdown()


@pytest.fixture
def ray_backend(local_ray):
    set_backend("ray")
    yield local_ray
    set_backend(None)


@pytest.fixture(autouse=True)
def _backend_reset():
    yield
    set_backend(None)


# --- choosing the backend, and its errors (no Ray instance needed) ---------------------------
def test_backend_comes_from_set_backend_else_the_environment(monkeypatch):
    monkeypatch.delenv("FGBENCH_BACKEND", raising=False)
    assert get_backend() == ("local", None)
    monkeypatch.setenv("FGBENCH_BACKEND", "ray")
    monkeypatch.setenv("FGBENCH_RAY_ADDRESS", "auto")
    assert get_backend() == ("ray", "auto")
    set_backend("local")
    assert get_backend() == ("local", None)
    set_backend(None)
    assert get_backend() == ("ray", "auto")
    monkeypatch.setenv("FGBENCH_BACKEND", "slurm")
    with pytest.raises(FgbenchError, match="FGBENCH_BACKEND 'slurm' unknown; choose from local, ray"):
        get_backend()
    with pytest.raises(FgbenchError, match="use --backend ray"):
        set_backend("local", address="auto")


def test_missing_ray_names_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(FgbenchError, match=r"needs Ray.*pip install 'fgbench\[ray\]'"):
        set_backend("ray")
    monkeypatch.setenv("FGBENCH_BACKEND", "ray")  # the environment variable says the same at first use
    with pytest.raises(FgbenchError, match=r"pip install 'fgbench\[ray\]'"):
        run_parallel(square_in_worker, [1, 2], workers=2)

    from fgbench.cli import app

    result = CliRunner().invoke(app, ["--backend", "ray", "list", "profiles"])
    assert result.exit_code == 2 and "pip install 'fgbench[ray]'" in result.output


def test_unreachable_cluster_fails_fast_and_says_so(monkeypatch):
    import ray

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(ray, "is_initialized", lambda: False)  # as in a fresh process, even after other tests
    set_backend("ray", address=f"127.0.0.1:{port}")
    with pytest.raises(FgbenchError, match=rf"cannot reach the Ray cluster at '127.0.0.1:{port}'.*ray start --head"):
        run_parallel(square_in_worker, [1, 2], workers=2)
    parallel._check_reachable("auto")  # left to Ray: it finds the cluster of this node


def test_cli_backend_option():
    from fgbench.cli import app

    runner = CliRunner()
    result = runner.invoke(app, ["--backend", "local", "--address", "auto", "list", "profiles"])
    assert result.exit_code == 2 and "use --backend ray" in result.output
    result = runner.invoke(app, ["--backend", "ray", "list", "profiles"])
    assert result.exit_code == 0 and get_backend() == ("ray", None)
    result = runner.invoke(app, ["list", "profiles"])  # neither option: back to the environment's choice
    assert result.exit_code == 0 and get_backend()[0] == os.environ.get("FGBENCH_BACKEND", "local")


# --- on a local Ray instance -------------------------------------------------------------------
def test_ray_results_in_input_order_as_the_local_backend(ray_backend):
    items = list(range(12))
    set_backend("local")
    local = [r[0] for r in run_parallel(square_in_worker, items, workers=1)]
    set_backend("ray")
    on_ray = run_parallel(square_in_worker, items, workers=2)
    assert [r[0] for r in on_ray] == local == [x * x for x in items]
    assert {r[1] for r in on_ray}.isdisjoint({os.getpid()})  # ran in Ray workers, not here
    assert {r[3] for r in on_ray} == {"1"}  # one thread each
    # worker processes are reused, so state cached in module globals survives between items
    per_pid = {}
    for _, pid, n, _ in on_ray:
        per_pid.setdefault(pid, []).append(n)
    assert max(len(v) for v in per_pid.values()) > 1
    assert all(sorted(v) == list(range(min(v), min(v) + len(v))) for v in per_pid.values())
    assert run_parallel(square_in_worker, [], workers=2) == []


def test_a_task_error_is_raised_as_its_own_type(ray_backend):
    with pytest.raises(SpecError, match="item 3 is bad"):
        run_parallel(fail_on_three, [1, 2, 3, 4], workers=2)


def test_rollout_collection_is_identical_on_both_backends(ray_backend, tmp_path):
    """A real stage: the same seeded lift rollouts (features, actions, observations, frames,
    outcomes) whichever backend ran them."""
    from fgbench.data import load_rollouts
    from fgbench.pipeline import policy_config
    from fgbench.policy import BCPolicy
    from fgbench.rollout import CollectConfig, collect

    torch.manual_seed(0)
    config = policy_config("lift", "low_dim")
    dims = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
    policy = BCPolicy(config, dims, {k: (np.zeros(d), np.ones(d)) for k, d in dims.items()})
    policy_path = policy.save(tmp_path / "lift.pt")  # untrained: the outcome does not matter, equality does
    collect_config = CollectConfig("lift", n=3, seed=11, horizon=15, record_frames=True)

    on_ray = load_rollouts(collect(policy_path, collect_config, workers=2, out=tmp_path / "ray.hdf5"))
    set_backend("local")
    local = load_rollouts(collect(policy_path, collect_config, workers=1, out=tmp_path / "local.hdf5"))
    assert [r.seed for r in on_ray] == [r.seed for r in local] == [11, 12, 13]
    for a, b in zip(local, on_ray):
        np.testing.assert_array_equal(a.features, b.features)
        np.testing.assert_array_equal(a.frames, b.frames)
        assert a.obs.keys() == b.obs.keys()
        for key in a.obs:
            np.testing.assert_array_equal(a.obs[key], b.obs[key])
        assert a.success == b.success and a.first_success_step == b.first_success_step
    from fgbench.hdf5io import read_dataset

    for a, b in zip(read_dataset(tmp_path / "local.hdf5"), read_dataset(tmp_path / "ray.hdf5")):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.rewards, b.rewards)
