import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _isolated_outputs(tmp_path_factory, monkeypatch):
    """Tests never write into the developer's .fgbench_cache/ or results/: one cache and one results
    directory for the whole session (tests that need a cold cache set their own)."""
    root = tmp_path_factory.getbasetemp()
    monkeypatch.setenv("FGBENCH_CACHE", str(root / "session-cache"))
    monkeypatch.setenv("FGBENCH_RESULTS", str(root / "session-results"))


@pytest.fixture(autouse=True)
def _torch_threads_restored():
    """A test that changes torch's thread count gives it back: a policy trained later in the session
    would otherwise get other floats (the smoke run's second policy then succeeds in none of its
    training rollouts)."""
    import torch

    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.fixture
def fresh_task_registry(monkeypatch):
    """A task registry reloaded from disk, so a test that adds task files leaves no trace."""
    from fgbench import taskspec

    registry = taskspec.Registry("task", loader=taskspec._load_builtin_tasks)
    monkeypatch.setattr(taskspec, "TASKS", registry)
    return registry


@pytest.fixture
def synthetic_sets():
    """Detection-protocol rollout sets without a simulator: random-walk features, and failures
    that jump by +3 in every dimension halfway through (easy to detect for any sane detector)."""
    import numpy as np

    from fgbench.data import Rollout
    from fgbench.protocols.common import RolloutSets

    rng = np.random.default_rng(0)

    def rollout(fail: bool) -> Rollout:
        f = np.cumsum(rng.normal(0, 0.1, (30, 6)), 0)
        if fail:
            f[15:] += 3.0
        return Rollout(features=f, success=not fail, condition="in_domain", action_dim=2)

    train = [rollout(i % 4 == 0) for i in range(12)]
    calib = [rollout(False) for _ in range(10)]
    test = [rollout(i % 2 == 0) for i in range(12)]
    return RolloutSets(train, calib, test, files={"train": "t", "calib": "c", "test/in_domain": "x"})
