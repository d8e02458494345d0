import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def fresh_task_registry(monkeypatch):
    """A task registry reloaded from disk, so a test that adds task files leaves no trace."""
    from fgbench import taskspec

    registry = taskspec.Registry("task", loader=taskspec._load_builtin_tasks)
    monkeypatch.setattr(taskspec, "TASKS", registry)
    return registry
