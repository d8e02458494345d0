"""Training time and memory peak of each pipeline stage, at the smoke profile's (small) sizes.

    stage/demos                scripted-expert demos (fgbench.demos.generate_demos, 1 process)
    stage/train_policy         BC policy training, lift low_dim, the smoke profile's config
    stage/collect              smoke-sized training rollouts (run_policy_episode, 1 process)
    fit/<detector>             Detector.fit on those rollouts (all counted as successes: the timing
                               is the point), the smoke profile's detector config
    fit/failguard-default-profile   FailGuard's training step at the default profile's size
    score/<detector>           Detector.score (the vectorised scoring the protocols use) afterwards

Memory: the stage's peak resident set size (VmHWM after resetting it through
/proc/self/clear_refs) and its growth over the size at the stage's start.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from benchutil import QUICK, measure_memory, set_figure, size

from fgbench.detector import DETECTORS

TINY_IMAGE = {
    "anomalyclip": dict(clip_model="tiny", device="cpu", prompts="handcrafted"),
    "saa_plus": dict(sam_model="tiny", clip_model="tiny", device="cpu", points_per_side=4, pred_iou_thresh=0.0,
                     stability_score_thresh=0.0, max_region_area=1.0),
}
FIT_CASES = [n for n in DETECTORS.names()] + [f"{n}-tiny" for n in TINY_IMAGE if n in DETECTORS.names()]


def test_demos(benchmark, tmp_path):
    from fgbench.demos import DemoConfig, generate_demos

    n = size(3, 2)
    outs = iter(range(100))
    with measure_memory(benchmark.extra_info):
        benchmark.pedantic(lambda: generate_demos(DemoConfig("lift", n=n), workers=1,
                                                  out=tmp_path / f"demos{next(outs)}.hdf5", force=True),
                           rounds=1, iterations=1)
    set_figure(benchmark, id="stage/demos", group="training", kind="time", unit="s", work=n,
               figure="lift scripted-expert demos, seconds per kept demo (1 process)")


@pytest.fixture(scope="module")
def smoke_demos(smoke_profile):
    from fgbench.pipeline import ensure_demos

    return ensure_demos("lift", "low_dim", smoke_profile.demos)


def test_train_policy(benchmark, smoke_profile, smoke_demos):
    from fgbench.demos import load_demos
    from fgbench.pipeline import policy_config
    from fgbench.policy import train_policy

    overrides = dict(smoke_profile.policy_config.get("low_dim", {}))
    steps = int(overrides.get("steps", 1500)) if not QUICK else 300
    config = policy_config("lift", "low_dim", **{**overrides, "steps": steps})
    keys = [*config.obs_keys, *config.image_keys]
    train, valid = load_demos(smoke_demos, keys, "train"), load_demos(smoke_demos, keys, "valid")
    with measure_memory(benchmark.extra_info):
        benchmark.pedantic(lambda: train_policy(config, train, valid), rounds=1, iterations=1)
    set_figure(benchmark, id="stage/train_policy", group="training", kind="time", unit="ms/step", work=steps,
               figure=f"BC policy training, lift low_dim, smoke config ({steps} steps x batch {config.batch_size}, "
                      f"{len(train)} demos), per step")


@pytest.fixture(scope="module")
def train_rollouts(smoke_policy, smoke_profile, smoke_horizon):
    """The smoke profile's training split (its seeds), collected in this process."""
    from fgbench.data import load_rollouts
    from fgbench.rollout import CollectConfig, collect

    n = size(smoke_profile.train_rollouts, 4)
    config = CollectConfig("lift", "low_dim", "in_domain", n=n, seed=10_000, fixed_length=True, horizon=smoke_horizon,
                           record_frames=False)
    rollouts = load_rollouts(collect(smoke_policy, config, workers=1), with_frames=False)
    for r in rollouts:  # fit() keeps only successes; every rollout counts here, whatever its outcome
        r.success = True
    return rollouts


def test_collect(benchmark, smoke_policy, smoke_horizon):
    from fgbench.rollout import CollectConfig, run_policy_episode

    n = size(4, 2)
    config = CollectConfig("lift", "low_dim", "in_domain", n=n, seed=10_000, fixed_length=True, horizon=smoke_horizon,
                           record_frames=False)
    jobs = [(str(smoke_policy), "bench", config, config.seed + i) for i in range(n)]
    run_policy_episode(jobs[0])  # build the env first: its cost is in test_rollout_throughput
    with measure_memory(benchmark.extra_info):
        benchmark.pedantic(lambda: [run_policy_episode(j) for j in jobs], rounds=1, iterations=1)
    set_figure(benchmark, id="stage/collect", group="training", kind="time", unit="s", work=n,
               figure=f"lift rollouts, seconds per rollout of {smoke_horizon} steps (1 process, env built)")


@pytest.mark.parametrize("label", FIT_CASES)
def test_fit(benchmark, label, smoke_profile, train_rollouts):
    name = label.removesuffix("-tiny")
    cls = DETECTORS.get(name)
    config = dict(smoke_profile.detector_config.get(name, {}))
    if label.endswith("-tiny"):
        config = TINY_IMAGE[name]
    else:
        reason = cls.unavailable_reason(**config)
        if reason is not None:
            pytest.skip(f"not run: weights absent ({reason.split(';')[0].removeprefix('weights missing: ')})")
    train = [] if cls.traits().consumes == "images" else train_rollouts
    dets = []

    def fit():
        det = cls(seed=0, **config)
        det.fit(train)
        dets.append(det)

    with measure_memory(benchmark.extra_info):
        benchmark.pedantic(fit, rounds=1 if cls.traits().consumes == "images" or name == "failguard" else size(2, 1),
                           iterations=1)
    steps = sum(len(r) for r in train)
    notes = ["tiny random test model (tests/test_vision_baselines.py), not the real model's cost"] \
        if label.endswith("-tiny") else []
    figures = []
    if cls.traits().consumes != "images":
        det = dets[-1]
        times = []
        for _ in range(3):
            start = time.perf_counter()
            det.score(train[0])
            times.append(time.perf_counter() - start)
        figures.append(dict(id=f"score/{label}", group="training", kind="time", unit="us/step",
                            value=float(np.median(times)) / len(train[0]) * 1e6,
                            figure=f"{name}.score() of one {len(train[0])}-step rollout, per step"))
    set_figure(benchmark, id=f"fit/{label}", group="training", kind="time", unit="s", figures=figures, notes=notes,
               figure=f"{name}.fit, smoke config" + (f", {len(train)} rollouts ({steps} steps)" if train else ""))


@pytest.mark.parametrize("name", ["failguard", "failguard_plus"])
def test_fit_failguard_default_profile(benchmark, train_rollouts, name):
    """FailGuard's and failguard_plus's cost per training step at the default profile's size (their
    steps scale the stage), side by side on the same rollouts."""
    from fgbench.profile import PROFILES

    config = dict(PROFILES.get("default").detector_config[name])
    steps = size(20, 5)
    config.update(steps=steps, eval_every=steps)
    cls = DETECTORS.get(name)
    with measure_memory(benchmark.extra_info):
        benchmark.pedantic(lambda: cls(seed=0, **config).fit(train_rollouts), rounds=1, iterations=1)
    set_figure(benchmark, id=f"fit/{name}-default-profile", group="training", kind="time", unit="ms/step",
               work=steps,
               figure=f"{name}.fit at the default profile's size (batch {config['batch_size']}, window "
                      f"{config['window']}, {config.get('negatives_per_positive', 4)} negatives per positive), per "
                      f"training step ({steps} steps, one validation pass included)",
               notes=[f"the default profile trains {PROFILES.get('default').detector_config[name]['steps']} steps"])
