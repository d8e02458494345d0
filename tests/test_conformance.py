"""The conformance kit (fgbench.testing.check_detector) on every registered detector, the README's
example plug-in, and detectors that break the contract in the ways it is meant to catch."""

import sys
from pathlib import Path

import numpy as np
import pytest

from fgbench.data import Frame, Rollout
from fgbench.detector import DETECTORS, Detector
from fgbench.errors import FgbenchError
from fgbench.testing import CHECKS, ConformanceError, check_detector, synthetic_rollouts

# Small configs: the checks are about the contract, not about how well a detector learns. The image
# detectors run on tiny random models (no weights), the learned ones for a few steps.
KIT_CONFIG = {
    "failguard": dict(hidden_dim=16, layers=1, heads=2, ffn_dim=32, window=6, steps=20, eval_every=10, batch_size=8,
                      lr=1e-3, negatives_per_positive=2),
    "failguard_plus": dict(hidden_dim=16, layers=1, heads=2, ffn_dim=32, window=6, steps=20, eval_every=10,
                           batch_size=8, lr=1e-3, negatives_per_positive=2, dims_fraction=0.3, distance_weight=0.5,
                           phase=1.0),
    "deep_svdd": dict(hidden=(16, 8), rep_dim=4, epochs=4, pretrain_epochs=2, lr=1e-3, batch_size=64),
    "lstm_ed": dict(window=4, hidden=8, steps=20, eval_every=10, batch_size=16),
    "simplenet": dict(noise_std="auto", epochs=3, passes_per_epoch=1, batch_size=64),
    "logpzo": dict(hidden=(16, 16), steps=20, batch_size=32),
    "rnd": dict(hidden=(16, 16), target_hidden=(16,), out_dim=8, steps=20, batch_size=32),
    "pca_kmeans": dict(clusters=8),
    "safe_mlp": dict(hidden=16, epochs=20),
    "safe_lstm": dict(hidden=8, epochs=10),
    "anomalyclip": dict(clip_model="tiny", device="cpu", prompts="handcrafted"),
    "saa_plus": dict(sam_model="tiny", clip_model="tiny", device="cpu", points_per_side=4, pred_iou_thresh=0.0,
                     stability_score_thresh=0.0, max_region_area=1.0),
}
SIZE = {"anomalyclip": dict(steps=6, rollouts=2), "saa_plus": dict(steps=6, rollouts=2)}  # per-frame models are slow


@pytest.mark.parametrize("name", DETECTORS.names())
def test_every_registered_detector_passes_the_kit(name):
    assert check_detector(name, **SIZE.get(name, {}), **KIT_CONFIG.get(name, {})) == list(CHECKS)


def test_every_built_in_input_option_passes_the_kit():
    for name in ("deep_svdd", "lstm_ed", "simplenet", "logpzo", "rnd", "pca_kmeans", "safe_mlp", "safe_lstm"):
        check_detector(name, **KIT_CONFIG[name], input="low_dim")
    check_detector("failguard", **KIT_CONFIG["failguard"], train_on="mixed")  # an oracle: fits on failures too


def test_the_example_plugin_s_own_tests_pass(monkeypatch):
    """examples/fgbench-zscore/tests, run as its author would after `pip install -e` (which the
    path entry stands in for): the kit and a behaviour test."""
    import importlib.util

    example = Path(__file__).resolve().parent.parent / "examples" / "fgbench-zscore"
    monkeypatch.syspath_prepend(str(example))
    spec = importlib.util.spec_from_file_location("example_tests", example / "tests" / "test_zscore.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    tests = [getattr(module, n) for n in dir(module) if n.startswith("test_")]
    assert len(tests) == 2
    for test in tests:
        test()
    assert check_detector(module.ZScore) == list(CHECKS)
    sys.modules.pop("fgbench_zscore", None)


class _Mean(Detector):
    """A well-behaved base: score = distance of the step's features from the training mean."""

    name = "mean"

    def fit(self, train):
        self.mean = np.concatenate([r.features for r in train]).mean(0)

    def reset(self):
        if not hasattr(self, "mean"):
            raise FgbenchError("mean is not fitted: call fit() first")

    def step(self, frame: Frame) -> float:
        return float(np.abs(frame.features - self.mean).sum())

    def score(self, rollout: Rollout) -> np.ndarray:
        self.reset()
        return np.abs(rollout.features - self.mean).sum(1)


def test_a_well_behaved_detector_passes():
    assert check_detector(_Mean) == list(CHECKS)


class _Peeks(_Mean):  # normalises by the whole episode's maximum: needs the future
    name = "peeks"

    def score(self, rollout):
        s = super().score(rollout)
        return s / s.max()


class _Unseeded(_Mean):  # a random projection drawn from the global generator, not from self.seed
    name = "unseeded"

    def fit(self, train):
        super().fit(train)
        self.w = np.random.normal(size=len(self.mean))

    def step(self, frame):
        return float(np.abs((frame.features - self.mean) * self.w).sum())

    def score(self, rollout):
        self.reset()
        return np.abs((rollout.features - self.mean) * self.w).sum(1)


class _Sloppy(_Mean):
    name = "sloppy"

    def __init__(self, seed=0, **config):
        super().__init__(seed=seed)  # drops **config
        self.consumes = "features"  # a trait set per instance
        self.norm = lambda x: np.abs(x).sum(-1)  # pickle cannot store a lambda

    def reset(self):
        pass  # no fitted check: AttributeError below

    def step(self, frame):
        return float(self.norm(frame.features - self.mean))

    def score(self, rollout):
        return self.norm(rollout.features - self.mean)


def test_a_detector_that_peeks_at_future_steps_fails_causal():
    with pytest.raises(ConformanceError) as err:
        check_detector(_Peeks)
    message = str(err.value)
    assert message.startswith("peeks fails 2 conformance check(s):")
    assert "- causal: changing steps 8.. of a 24-step rollout changed the score of step 0" in message
    assert "- streaming: peeks: step() gave" in message and "must equal streaming" in message


def test_an_unseeded_detector_fails_seeded():
    with pytest.raises(ConformanceError, match=r"(?s)unseeded fails 1 conformance.*- seeded: two fits with seed 0 "
                                               r"scored step 0 of rollout 0 .*derive every random draw from self.seed"):
        check_detector(_Unseeded)


def test_dropped_config_unclear_unfitted_error_and_unpicklable_state_are_named():
    with pytest.raises(ConformanceError) as err:
        check_detector(_Sloppy, width=3)
    message = str(err.value)
    assert "sloppy fails 3 conformance check(s)" in message
    assert "- config: the instance has seed=0, config={}; pass seed and **config on to super().__init__" in message
    assert "; and __init__ sets ['consumes'] on the instance" in message
    assert "- unfitted: score() before fit() raised AttributeError" in message
    assert "- pickles: pickling the fitted detector failed" in message


def test_bad_scores_are_reported_with_the_protocol_s_message():
    class Short(_Mean):
        name = "short"

        def score(self, rollout):
            return super().score(rollout)[:3]

    with pytest.raises(ConformanceError, match=r"- finite: short.score returned 3 score\(s\) of shape \(3,\) for "
                                               r"the 24-step rollout seed 2000"):
        check_detector(Short)


def test_a_detector_that_cannot_run_here_says_so():
    class NoWeights(_Mean):
        name = "noweights"

        @classmethod
        def unavailable_reason(cls, **config):
            return "weights missing"

    with pytest.raises(ConformanceError, match=r"noweights cannot run here \(weights missing\); check it with a "
                                               "config that can"):
        check_detector(NoWeights)


def test_synthetic_rollouts_have_every_input_and_failures_that_jump():
    rs = synthetic_rollouts(4, fail_every=2, steps=10, image_size=16)
    assert [r.success for r in rs] == [False, True, False, True]
    assert rs[0].frames.shape == (10, 16, 16, 3) and rs[0].frames.dtype == np.uint8
    assert sorted(rs[0].obs) == ["object", "robot0_eef_pos"] and rs[0].action_dim == 2 and rs[0].hidden_dim == 4
    jump = rs[0].features[5:].mean() - rs[0].features[:5].mean()
    assert jump > 2.0 and rs[0].frames[6, 0, 0].min() == 250 and rs[1].frames[6, 0, 0].max() < 250


def test_rollout_facts_are_typed_fields_and_meta_cannot_shadow_them():
    r = Rollout(features=np.zeros((5, 6)), success=True, action_dim=2, condition="in_domain+displace_object",
                disturbance_start=3, seed=7, meta={"task": "lift"})
    assert (r.hidden_dim, r.condition, r.disturbance_start, r.seed) == (4, "in_domain+displace_object", 3, 7)
    with pytest.raises(ValueError, match=r"\['condition', 'seed'\] are Rollout fields, not meta keys: pass "
                                         r"condition=\.\.\., seed=\.\.\."):
        Rollout(features=np.zeros((5, 6)), success=True, meta={"seed": 7, "condition": "in_domain"})
    with pytest.raises(ValueError, match="action_dim 9 does not fit 6-d features"):
        Rollout(features=np.zeros((5, 6)), success=True, action_dim=9)
