"""The plug-in's own tests: fgbench's conformance kit, then what this detector should do.
Run with `pip install -e examples/fgbench-zscore && pytest examples/fgbench-zscore/tests`."""

from fgbench.testing import check_detector, synthetic_rollouts
from fgbench_zscore import ZScore


def test_zscore_meets_the_detector_contract():
    check_detector(ZScore)  # raises, listing every broken rule, if it does not


def test_zscore_scores_a_failure_s_jump_above_every_success_step():
    det = ZScore()
    det.fit(synthetic_rollouts(8))
    success, failure = synthetic_rollouts(2, fail_every=2, seed=3)[::-1]
    assert det.score(failure)[-1] > det.score(success).max()
