"""Per-step monitoring latency of every registered detector at batch 1 on one CPU thread.

Target (issue 8): FailGuard and the feature baselines under 1 ms per step at window 32; the
control period at 20 Hz is 50 ms. Baseline: the low-dim BC policy's own act() at batch 1.

Networks are untrained (a forward pass costs the same whatever the weights); the reference data
has the default profile's size (50 training rollouts x 200 steps), which is what kNN searches.
The image detectors need CLIP / SAM weights; where those are absent they are measured on the tiny
random models of tests/test_vision_baselines.py (labelled so: not their real cost) and the real
ones are reported "not run".
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from benchutil import set_figure

from fgbench.data import Rollout
from fgbench.detector import DETECTORS, get_detector
from fgbench.profile import PROFILES

FEATURE_DIM = 135  # h (128) + a (7), as the BC policies produce
LOW_DIM = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}  # lift
TRAIN_ROLLOUTS, TRAIN_STEPS = 50, 200  # the default profile's training set
TARGET_1MS = {"on": "value", "op": "<", "value": 1.0, "text": "< 1 ms at window 32"}

# Architecture-preserving overrides that make fit() cheap: one epoch or step of training.
FAST_FIT = {
    "deep_svdd": dict(epochs=1, pretrain_epochs=1, lr_milestone=0),
    "lstm_ed": dict(steps=1, eval_every=1),
    "simplenet": dict(epochs=1, passes_per_epoch=1),
}
TINY_IMAGE = {
    "anomalyclip": dict(clip_model="tiny", device="cpu", prompts="handcrafted"),
    "saa_plus": dict(sam_model="tiny", clip_model="tiny", device="cpu", points_per_side=4, pred_iou_thresh=0.0,
                     stability_score_thresh=0.0, max_region_area=1.0),
}
IMAGE_NOTE = "tiny random test model (tests/test_vision_baselines.py), not the real model's cost"


def _default_config(name: str) -> dict:
    return dict(PROFILES.get("default").detector_config.get(name, {}))


def _cases() -> dict[str, tuple[str, dict, str]]:
    """label -> (detector, config, variant description), every registered detector at least once."""
    cases: dict[str, tuple[str, dict, str]] = {}
    fg = _default_config("failguard")
    cases["failguard-default-profile"] = ("failguard", fg, f"default profile's size, window {fg.get('window', 32)}")
    cases["failguard-default-profile-w32"] = ("failguard", {**fg, "window": 32}, "default profile's size, window 32")
    cases["failguard-paper"] = ("failguard", {}, "paper size (512 wide, 4 layers x 8 heads), window 32")
    for name in DETECTORS.names():
        if name == "failguard":
            continue
        cls = DETECTORS.get(name)
        if cls.traits().consumes == "images" and name in TINY_IMAGE:
            cases[f"{name}-tiny"] = (name, TINY_IMAGE[name], IMAGE_NOTE)
            cases[name] = (name, _default_config(name), "real model (needs weights)")
        else:
            cases[name] = (name, _default_config(name), "default profile's config")
    return cases


CASES = _cases()


def _rollout(rng, steps: int) -> Rollout:
    return Rollout(
        features=rng.normal(size=(steps, FEATURE_DIM)).astype(np.float32),
        success=True,
        obs={k: rng.normal(size=(steps, d)) for k, d in LOW_DIM.items()},
        frames=rng.integers(0, 256, size=(steps, 84, 84, 3), dtype=np.uint8),
        action_dim=7, condition="in_domain",
    )


def _fitted(name: str, config: dict):
    rng = np.random.default_rng(0)
    cls = get_detector(name)
    if name == "failguard":  # untrained weights cost the same per step; skip the training time
        from fgbench.baselines.failguard import FailGuardNet

        det = cls(seed=0, **config)
        det._standardise_fit([_rollout(rng, 400)])
        det.net = FailGuardNet(FEATURE_DIM, det.cfg).eval()
        return det, _rollout(rng, 64)
    config = {**config, **FAST_FIT.get(name, {})}
    det = cls(seed=0, **config)
    if cls.traits().consumes == "images":  # the tiny vision models need no training data
        det.fit([])
        return det, _rollout(rng, 16)
    feats = rng.normal(size=(TRAIN_ROLLOUTS * TRAIN_STEPS, FEATURE_DIM)).astype(np.float32)
    obs = {k: rng.normal(size=(TRAIN_ROLLOUTS * TRAIN_STEPS, d)) for k, d in LOW_DIM.items()}
    train = [Rollout(features=f, success=True, obs={k: v[i * TRAIN_STEPS:(i + 1) * TRAIN_STEPS] for k, v in obs.items()},
                     action_dim=7, condition="in_domain")
             for i, f in enumerate(np.split(feats, TRAIN_ROLLOUTS))]
    det.fit(train)
    return det, _rollout(rng, 64)


def test_policy_act_latency(benchmark):
    """The baseline: one forward pass of the low-dim BC policy (encoder + decoder) at batch 1."""
    from fgbench.pipeline import policy_config
    from fgbench.policy import BCPolicy

    config = policy_config("lift", "low_dim")
    policy = BCPolicy(config, LOW_DIM, {k: (np.zeros(d), np.ones(d)) for k, d in LOW_DIM.items()}).eval()
    rng = np.random.default_rng(0)
    obs = [{k: rng.normal(size=d) for k, d in LOW_DIM.items()} for _ in range(64)]
    it = itertools.cycle(obs)
    benchmark(lambda: policy.act(next(it)))
    set_figure(benchmark, id="latency/policy.act", group="latency", kind="time", unit="ms",
               figure="policy.act, lift low_dim BC policy, batch 1 (baseline)")


@pytest.mark.parametrize("label", list(CASES))
def test_step_latency(benchmark, label):
    name, config, variant = CASES[label]
    cls = get_detector(name)
    if not label.endswith("-tiny"):
        reason = cls.unavailable_reason(**config)
        if reason is not None:
            pytest.skip(f"not run: weights absent ({reason.split(';')[0].removeprefix('weights missing: ')})")
    det, rollout = _fitted(name, config)
    frames = list(rollout.frames_iter())
    det.reset()
    warm = 40 if name == "failguard" else min(8, len(frames))
    for f in frames[:warm]:  # fill the window first: the steady state is a full window
        det.step(f)
    it = itertools.cycle(frames[warm:])
    benchmark(lambda: det.step(next(it)))
    window = getattr(getattr(det, "cfg", None), "window", None)
    info = dict(id=f"latency/{label}", group="latency", kind="time", unit="ms", baseline="latency/policy.act",
                figure=f"{name}.step(), {variant}" + (f", window {window}" if window and "window" not in variant else ""),
                notes=[IMAGE_NOTE] if label.endswith("-tiny") else [])
    if name == "failguard" and window == 32 or (cls.traits().consumes != "images" and not cls.traits().is_sanity and name != "failguard"):
        info["target"] = TARGET_1MS if name == "failguard" else {**TARGET_1MS, "text": "< 1 ms"}
    set_figure(benchmark, **info)
