import os
from pathlib import Path

from typer.testing import CliRunner

from fgbench.cli import app

runner = CliRunner()


def test_help_on_every_command():
    for args in ([], ["list"], ["env-check"], ["demos"], ["train-policy"], ["collect"], ["run"], ["restart"], ["timing"], ["ablate"], ["cache"], ["leaderboard"],
                 ["report"], ["list", "tasks"], ["list", "detectors"], ["list", "profiles"]):
        result = runner.invoke(app, [*args, "--help"])
        assert result.exit_code == 0, (args, result.output)
        assert "Usage" in result.output


def test_list_tasks_shows_five_tasks_and_their_variants():
    result = runner.invoke(app, ["list", "tasks"], env={"COLUMNS": "250"})
    assert result.exit_code == 0
    for task in ("lift", "can", "square", "tool_hang", "transport"):
        assert task in result.output
    for variant in ("ood_texture", "ood_object", "ood_nut_shape", "ood_tool_rotation", "ood_hammer_rotation", "ood_all"):
        assert variant in result.output


def test_list_detectors_and_profiles():
    result = runner.invoke(app, ["list", "detectors"], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and "episode_length" in result.output and "sanity" in result.output
    # one short line per detector (no weights here): the full reasons only with --verbose
    clip_row = next(line for line in result.output.splitlines() if "anomalyclip" in line)
    assert "not run: pretrained weights missing" in clip_row and "--verbose" in result.output
    assert len(result.output.splitlines()) < 40
    verbose = runner.invoke(app, ["list", "detectors", "--verbose"], env={"COLUMNS": "200"})
    assert verbose.exit_code == 0 and "anomalyclip:" in verbose.output and "weights" in verbose.output
    result = runner.invoke(app, ["list", "profiles"], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and all(p in result.output for p in ("smoke", "default", "paper"))


def test_env_check_unknown_task_names_the_known_ones():
    result = runner.invoke(app, ["env-check", "--task", "stack"], env={"COLUMNS": "200"})
    assert result.exit_code == 2
    assert "unknown task 'stack'" in result.output and "lift" in result.output


def test_env_check_passes_for_lift(monkeypatch):
    result = runner.invoke(app, ["env-check", "--task", "lift", "--modality", "low_dim", "--steps", "2"],
                           env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "robosuite" in result.output and "MUJOCO_GL" in result.output
    assert "lift/ood_all/low_dim: ok" in result.output
    assert "env-check passed" in result.output


def test_extra_task_file_option(tmp_path, fresh_task_registry):
    path = tmp_path / "mine.toml"
    path.write_text("""
name = "my_task"
env_name = "Lift"
robots = ["Panda"]
horizon = 10
[modalities.low_dim]
obs_keys = ["object"]
[variants.in_domain]
""")
    result = runner.invoke(app, ["--task-file", str(path), "list", "tasks"], env={"COLUMNS": "250"})
    assert result.exit_code == 0 and "my_task" in result.output
    result = runner.invoke(app, ["--task-file", str(tmp_path / "missing.toml"), "list", "tasks"])
    assert result.exit_code == 2 and "does not exist" in result.output


def test_a_task_file_overrides_a_built_in_task_here_and_in_worker_processes(tmp_path, fresh_task_registry,
                                                                            monkeypatch):
    from fgbench.taskspec import get_task

    monkeypatch.delenv("FGBENCH_TASK_FILES", raising=False)  # the CLI sets it; restored after the test
    original = (Path(__file__).parent.parent / "tasks" / "lift.toml").read_text()
    path = tmp_path / "lift.toml"
    path.write_text(original.replace("post_success_steps = 40", "post_success_steps = 40\nn = 100"))
    result = runner.invoke(app, ["--task-file", str(path), "list", "tasks"])
    assert result.exit_code == 0, result.output
    assert get_task("lift").demos["n"] == 100  # not undone when the built-ins load later
    assert os.environ["FGBENCH_TASK_FILES"] == str(path.resolve())  # spawned workers load it too


def test_demos_import_reports_what_is_wrong(tmp_path):
    (tmp_path / "x.hdf5").write_text("junk")
    result = runner.invoke(app, ["demos", "import", str(tmp_path / "x.hdf5")])
    assert result.exit_code == 2 and "truncated, corrupt or not HDF5" in result.output


def test_demos_without_task_or_subcommand_explains():
    result = runner.invoke(app, ["demos"])
    assert result.exit_code == 2 and "give --task" in result.output


def test_train_policy_unknown_task():
    result = runner.invoke(app, ["train-policy", "--task", "stack"])
    assert result.exit_code == 2 and "unknown task 'stack'" in result.output


def test_the_commit_is_read_when_the_command_starts():
    # rows written at the end of a long run must name the code that ran, even if HEAD moved meanwhile
    from fgbench.provenance import git_commit

    git_commit.cache_clear()
    assert runner.invoke(app, ["list", "tasks"]).exit_code == 0
    assert git_commit.cache_info().currsize == 1


def test_restart_defaults_to_the_profiles_restart_detectors_and_seeds(monkeypatch):
    from fgbench import cli

    jobs = []
    monkeypatch.setattr(cli, "_run_one", lambda job, profile, workers, force=False: jobs.append((job, profile)))
    result = runner.invoke(app, ["restart", "--task", "lift"])
    assert result.exit_code == 0, result.output
    [(job, profile)] = jobs
    assert job.detectors == profile.restart_detectors == ("failguard", "mahalanobis")
    assert job.seeds == tuple(range(profile.restart_seeds)) == (0,)  # not the profile's 3 detection seeds
