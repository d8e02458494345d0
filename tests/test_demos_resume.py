"""Demo generation checkpoints its expert attempts: a killed run resumes, a run out of attempts
keeps them, and either way the demos file is the one an uninterrupted run writes."""

import numpy as np
import pytest

from fgbench import cache, demos
from fgbench.demos import DemoConfig, attempts_dir, generate_demos, load_demos
from fgbench.errors import FgbenchError
from fgbench.hdf5io import Episode


class FakeExpert:
    """Stands in for run_expert_episode: even seeds succeed, odd ones fail; counts the attempts and
    can be told to die (as a killed run does) after some of them."""

    def __init__(self, die_after: int | None = None):
        self.calls, self.die_after = [], die_after

    def __call__(self, job):
        _, seed, *_ = job
        if self.die_after is not None and len(self.calls) == self.die_after:
            raise KeyboardInterrupt
        self.calls.append(seed)
        if seed % 2:
            return seed, None, 0.1
        T = 4
        ep = Episode(obs={"object": np.full((T, 2), float(seed))}, actions=np.zeros((T, 7)), rewards=np.ones(T),
                     dones=np.eye(T)[-1].astype(np.int64), states=np.zeros((T, 3)),
                     attrs={"seed": seed, "first_success_step": 1})
        return seed, ep, 0.1


@pytest.fixture
def small_chunks(monkeypatch):
    monkeypatch.setattr(demos, "ATTEMPT_CHUNK", 3)


def _seeds(path):
    return [int(ep.attrs["seed"]) for ep in load_demos(path, ["object"])]


def test_a_killed_run_resumes_and_writes_what_an_uninterrupted_run_writes(small_chunks, monkeypatch, tmp_path):
    config = DemoConfig("lift", n=5)
    fresh = FakeExpert()
    monkeypatch.setattr(demos, "run_expert_episode", fresh)
    reference, stats = generate_demos(config, workers=1, out=tmp_path / "ref.hdf5")
    first = demos.DEMO_SEED_OFFSET
    assert _seeds(reference) == [first + 2 * i for i in range(5)]
    assert stats["expert_attempts"] == 9 and stats["expert_successes"] == 5  # up to the 5th success
    assert not attempts_dir(config).exists()  # removed once the demos file holds them

    killed = FakeExpert(die_after=7)  # two chunks of 3 checkpointed, the third dies midway
    monkeypatch.setattr(demos, "run_expert_episode", killed)
    with pytest.raises(KeyboardInterrupt):
        generate_demos(config, workers=1, out=tmp_path / "resumed.hdf5")
    assert not (tmp_path / "resumed.hdf5").exists()
    assert sorted(p.name for p in attempts_dir(config).glob("seeds-*.pkl")) == \
        [f"seeds-{first:09d}-{first + 2:09d}.pkl", f"seeds-{first + 3:09d}-{first + 5:09d}.pkl"]
    resumed = FakeExpert()
    monkeypatch.setattr(demos, "run_expert_episode", resumed)
    path, stats_resumed = generate_demos(config, workers=1, out=tmp_path / "resumed.hdf5")
    assert resumed.calls[0] == first + 6  # nothing checkpointed was attempted again
    assert _seeds(path) == _seeds(reference) and stats_resumed == stats
    for a, b in zip(load_demos(path, ["object"]), load_demos(reference, ["object"])):
        np.testing.assert_array_equal(a.obs["object"], b.obs["object"])


def test_running_out_of_attempts_keeps_them_for_a_smaller_n(small_chunks, monkeypatch, tmp_path):
    monkeypatch.setattr(demos, "run_expert_episode", FakeExpert())
    with pytest.raises(FgbenchError, match=r"only 2 of 4 attempts; 4 demos needed .*kept in .*reused"):
        generate_demos(DemoConfig("lift", n=4, max_attempts_factor=1), workers=1, out=tmp_path / "a.hdf5")
    assert not (tmp_path / "a.hdf5").exists()
    again = FakeExpert()
    monkeypatch.setattr(demos, "run_expert_episode", again)
    path, stats = generate_demos(DemoConfig("lift", n=2), workers=1, out=tmp_path / "b.hdf5")
    assert again.calls == [] and stats["expert_attempts"] == 3 and len(_seeds(path)) == 2
    assert attempts_dir(DemoConfig("lift", n=2)) == attempts_dir(DemoConfig("lift", n=50))  # n is not in the key
    assert attempts_dir(DemoConfig("lift", action_noise=0.1)) != attempts_dir(DemoConfig("lift"))


def test_unfinished_attempts_show_in_cache_ls_and_gc_removes_them(small_chunks, monkeypatch, tmp_path):
    monkeypatch.setattr(demos, "run_expert_episode", FakeExpert(die_after=4))
    with pytest.raises(KeyboardInterrupt):
        generate_demos(DemoConfig("lift", n=5), workers=1, out=tmp_path / "a.hdf5")
    entry = [e for e in cache.entries("demos") if e["name"] == attempts_dir(DemoConfig("lift")).name + "/"]
    assert len(entry) == 1 and entry[0]["bytes"] > 0
    cache.gc(older_than_days=0, stage="demos", now=entry[0]["mtime"] + 1)
    assert not attempts_dir(DemoConfig("lift")).exists()
