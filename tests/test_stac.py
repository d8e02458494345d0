"""STAC (Sentinel's temporal action consistency, baselines/stac.py): its score by hand, and the
*not applicable* row for a policy that predicts one action per step."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgbench.data import Rollout
from fgbench.detector import get_detector
from fgbench.errors import FgbenchError
from fgbench.profile import PROFILES
from fgbench.protocols.common import RolloutSets, not_run_reason
from fgbench.protocols.detection import evaluate
from fgbench.testing import synthetic_rollouts


def _chunked(chunks: np.ndarray, success: bool = True, grippers=(2,)) -> Rollout:
    steps, _, action_dim = chunks.shape
    return Rollout(features=np.zeros((steps, 4 + action_dim)), success=success, action_dim=action_dim,
                   action_chunks=chunks, gripper_dims=grippers)


def test_stac_sums_the_discrepancy_of_each_steps_chunk_with_the_previous_ones_overlap():
    rng = np.random.default_rng(0)
    chunks = rng.uniform(-1, 1, (5, 3, 3))  # 5 steps, chunks of 3, action dims (x, y, gripper)
    stac = get_detector("stac")(error="mse")
    stac.fit([_chunked(chunks)])
    by_hand = [0.0] + [np.mean((chunks[t - 1, 1:, :2] - chunks[t, :-1, :2]) ** 2) for t in range(1, 5)]
    np.testing.assert_allclose(stac.score(_chunked(chunks)), np.cumsum(by_hand), rtol=1e-6)

    mmd = get_detector("stac")(gamma=0.5, cumulative=False)
    mmd.fit([_chunked(chunks)])
    sq = [np.sum((chunks[t - 1, 1:, :2] - chunks[t, :-1, :2]) ** 2) for t in range(1, 5)]
    np.testing.assert_allclose(mmd.score(_chunked(chunks)), [0.0] + [2 - 2 * np.exp(-0.5 * d) for d in sq], rtol=1e-6)

    # the gripper command is left out: flipping it in every prediction changes nothing ...
    flipped = chunks.copy()
    flipped[:, :, 2] = rng.choice([-1.0, 1.0], flipped.shape[:2])
    np.testing.assert_array_equal(stac.score(_chunked(flipped)), stac.score(_chunked(chunks)))
    # ... unless asked to keep it
    keep = get_detector("stac")(error="mse", ignore_gripper=False)
    keep.fit([_chunked(chunks)])
    assert keep.score(_chunked(flipped))[-1] != keep.score(_chunked(chunks))[-1]
    # consistent predictions (every chunk the same trajectory, shifted) score zero
    path = rng.uniform(-1, 1, (7, 3))
    consistent = np.stack([path[t:t + 3] for t in range(5)])
    assert np.all(stac.score(_chunked(consistent)) == 0.0)


def test_stac_ranks_chunks_that_stop_agreeing_above_consistent_ones():
    from sklearn.metrics import roc_auc_score

    stac = get_detector("stac")()
    stac.fit(synthetic_rollouts(8, seed=1))
    test = synthetic_rollouts(12, fail_every=2, seed=2)
    assert roc_auc_score([r.failed for r in test], [stac.score(r).max() for r in test]) > 0.9


def test_a_policy_without_chunks_gets_a_not_applicable_row(synthetic_sets):
    profile = PROFILES.get("smoke")
    assert synthetic_sets.train[0].action_chunks is None
    reason = not_run_reason("stac", profile, synthetic_sets)
    assert reason.startswith("not applicable") and "action_chunk > 1" in reason
    (row,) = evaluate("stac", 0, synthetic_sets, profile, "lift", "low_dim")
    assert (row["metric"], row["reason"]) == ("not_run", reason)
    with_chunks = RolloutSets(synthetic_rollouts(6, seed=1), synthetic_rollouts(4, seed=3),
                              synthetic_rollouts(6, fail_every=2, seed=2), files={})
    assert not_run_reason("stac", profile, with_chunks) is None
    assert not_run_reason("mahalanobis", profile, synthetic_sets) is None  # the others are unaffected


def test_stac_says_what_is_wrong_with_its_input_or_config():
    stac = get_detector("stac")()
    plain = replace(synthetic_rollouts(1)[0], action_chunks=None)
    with pytest.raises(FgbenchError, match="record none: roll out a policy with action_chunk > 1"):
        stac.fit([plain])
    unknown_grippers = replace(synthetic_rollouts(1)[0], gripper_dims=None)
    with pytest.raises(FgbenchError, match="set ignore_gripper = false"):
        stac.fit([unknown_grippers])
    with pytest.raises(FgbenchError, match="call fit"):
        stac.score(synthetic_rollouts(1)[0])
    stac.fit(synthetic_rollouts(2))
    with pytest.raises(FgbenchError, match=r"fitted on action chunks of shape \(4, 2\)"):
        stac.score(synthetic_rollouts(1, chunk=3)[0])
    with pytest.raises(FgbenchError, match="unknown config"):
        get_detector("stac")(window=3)
    with pytest.raises(FgbenchError, match="error 'kl' unknown"):
        get_detector("stac")(error="kl")
