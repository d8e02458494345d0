import numpy as np

from fgbench.data import Rollout
from fgbench.detector import get_detector


def _rollout(length, seed, success=True):
    return Rollout(features=np.random.default_rng(seed).normal(size=(length, 5)), success=success)


def test_episode_length_counts_steps_and_batch_equals_stream():
    det = get_detector("episode_length")()
    r = _rollout(7, 0)
    np.testing.assert_array_equal(det.score(r), np.arange(1, 8))
    det.reset()
    assert [det.step(f) for f in r.frames_iter()] == list(range(1, 8))


def test_random_is_uniform_deterministic_and_seed_dependent():
    r = _rollout(2000, 1)
    a = get_detector("random")(seed=0).score(r)
    b = get_detector("random")(seed=0).score(r)
    c = get_detector("random")(seed=1).score(r)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.min() >= 0 and a.max() < 1
    assert abs(a.mean() - 0.5) < 0.03  # 2000 uniforms: std of the mean is 0.0065
    # unrelated to content order: scores of two different rollouts are not the same sequence
    assert not np.array_equal(a[:50], get_detector("random")(seed=0).score(_rollout(50, 2)))
