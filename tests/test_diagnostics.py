"""`fgbench.testing.diagnose` on every feature detector: how its score behaves away from the
training successes (distance, a smooth shift vs jitter, a new episode context, the episode start)."""

import pytest

from fgbench.detector import DETECTORS
from fgbench.testing import DIAGNOSTICS, diagnose
from test_conformance import KIT_CONFIG

# success-only feature detectors (the diagnostics fit on successes; oracles need failures too)
FEATURE_DETECTORS = [n for n in DETECTORS.names()
                     if DETECTORS.get(n).traits(**KIT_CONFIG.get(n, {})).kind == "method"
                     and DETECTORS.get(n).traits(**KIT_CONFIG.get(n, {})).consumes == "features"]
NET = dict(hidden_dim=32, layers=1, heads=2, ffn_dim=64, window=8, steps=200, eval_every=50, batch_size=16, lr=1e-3)


@pytest.mark.parametrize("name", FEATURE_DETECTORS)
def test_every_feature_detector_can_be_diagnosed(name):
    d = diagnose(name, episode_steps=40, **KIT_CONFIG.get(name, {}))
    assert set(d) == set(DIAGNOSTICS) and len(d["distance_scores"]) == 4
    assert all(0.0 <= d[k] <= 1.0 for k in ("shift_auroc", "jitter_auroc", "context_auroc", "early_max_fraction"))


@pytest.mark.parametrize("name", ["mahalanobis", "knn"])
def test_a_distance_rises_with_distance_and_sees_a_new_context(name):
    d = diagnose(name)
    assert d["monotone"] and d["jitter_auroc"] > 0.9 and d["context_auroc"] > 0.8 and d["early_max_fraction"] == 0


def test_failguard_plus_has_no_start_of_episode_artefact_and_sees_jitter():
    d = diagnose("failguard_plus", early_steps=8, **NET)
    # no more maxima in the first 8 of 60 steps than a max at a uniformly random step would put there
    assert d["early_max_fraction"] <= 8 / 60 and d["jitter_auroc"] > 0.75
    # squashed inputs: 100 σ away scores about what 3 σ does (unsquashed, it fell towards chance)
    assert d["distance_scores"][3] > d["distance_scores"][1] - 0.1
