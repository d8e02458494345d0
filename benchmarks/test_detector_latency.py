"""Per-step monitoring latency at batch 1 on one CPU thread (run with `make bench`).

Target (issue): FailGuard's step() under 1 ms at window 32; the control period at 20 Hz is 50 ms.
"""

import numpy as np
import pytest
import torch

from fgbench.data import Rollout
from fgbench.detector import get_detector

FEATURE_DIM = 135  # h (128) + a (7), as the BC policies produce

CONFIGS = {
    "failguard-paper": ("failguard", dict(window=32)),  # 512 wide, 4 layers x 8 heads
    "failguard-default-profile": ("failguard", dict(hidden_dim=128, layers=2, heads=4, ffn_dim=256, window=32)),
    "mahalanobis": ("mahalanobis", {}),
    "knn": ("knn", {}),
}


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _fitted(name, config):
    rng = np.random.default_rng(0)
    train = [Rollout(features=rng.normal(size=(100, FEATURE_DIM)), success=True) for _ in range(4)]
    det = get_detector(name)(seed=0, **config)
    if name == "failguard":  # untrained weights cost the same per step; skip the training time
        det._standardise_fit(train)
        from fgbench.baselines.failguard import FailGuardNet

        det.net = FailGuardNet(FEATURE_DIM, det.cfg).eval()
    else:
        det.fit(train)
    return det, Rollout(features=rng.normal(size=(64, FEATURE_DIM)), success=True)


@pytest.mark.parametrize("label", sorted(CONFIGS))
def test_step_latency_full_window(benchmark, label):
    name, config = CONFIGS[label]
    det, rollout = _fitted(name, config)
    frames = list(rollout.frames_iter())
    det.reset()
    for f in frames[:40]:  # fill the window first: the steady state is a full window
        det.step(f)
    it = iter(frames[40:] * 1000)
    benchmark(lambda: det.step(next(it)))
    assert benchmark.stats["mean"] > 0
