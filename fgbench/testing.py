"""The conformance kit: what fgbench requires of a detector, runnable in a plug-in's own tests.

    from fgbench.testing import check_detector

    def test_my_detector_conforms():
        check_detector(MyDetector, window=8)   # keyword arguments: the detector's config

`check_detector` fits the detector on synthetic rollouts (random-walk features [h, a], low-dim
observations, small camera frames and action chunks; failures jump halfway) the way the detection protocol does,
and checks the contract of `fgbench.detector`:

  config     `__init__` keeps the seed and config (`**config` passed on to Detector.__init__) and
             sets no trait (`consumes`, `needs_failures`, ...) on the instance
  unfitted   `step`/`score` before `fit` raise an FgbenchError (or give the fitted scores, for a
             detector whose fit learns nothing)
  fit        fits on successes only, unless it declares `needs_failures`
  finite     one finite score per step
  streaming  `score(rollout)` equals streaming the rollout through `reset()` and `step()`
  causal     changing steps t.. of a rollout changes no score before t
  seeded     two fits with the same seed give the same scores
  pickles    a pickled and reloaded fit gives the same scores (fits are cached as pickles)

Every failed check is listed in one ConformanceError (an AssertionError, so pytest shows it).
"""

from __future__ import annotations

import pickle
from dataclasses import fields, replace

import numpy as np

from fgbench.data import Rollout
from fgbench.detector import CONSUMES, Detector, Traits, get_detector
from fgbench.errors import FgbenchError

CHECKS = ("config", "unfitted", "fit", "finite", "streaming", "causal", "seeded", "pickles")


class ConformanceError(AssertionError):
    """A detector breaks the contract; the message lists each failed check and its fix."""


def synthetic_rollouts(n: int, *, fail_every: int = 0, steps: int = 24, hidden_dim: int = 4, action_dim: int = 2,
                       image_size: int = 32, frames: bool = True, seed: int = 0, chunk: int = 4) -> list[Rollout]:
    """`n` episodes of `steps` steps: a random walk in features [h, a] (hidden_dim + action_dim),
    two low-dim observation keys derived from it, with `frames` camera frames of a grey square
    that moves with it, and action chunks (`chunk` steps ahead: the walk's coming actions plus a
    little noise; the last action dim stands for a gripper). Every `fail_every`-th rollout (0:
    none) fails: from halfway its features jump by 3 in every dimension, a bright patch appears in
    its frames and its chunks stop agreeing with each other."""
    rng = np.random.default_rng(seed)
    chunk_rng = np.random.default_rng([seed, 1])  # its own stream: the other inputs are as before chunks
    out = []
    for i in range(n):
        fail = fail_every > 0 and i % fail_every == 0
        f = np.cumsum(rng.normal(0, 0.1, (steps, hidden_dim + action_dim)), 0)
        if fail:
            f[steps // 2:] += 3.0
        obs = {"object": np.tanh(f[:, :3]), "robot0_eef_pos": f[:, -3:] * 0.5}
        images = None
        if frames:
            images = np.full((steps, image_size, image_size, 3), 90, dtype=np.uint8)
            images += rng.integers(0, 12, images.shape, dtype=np.uint8)
            for t in range(steps):
                r, c = (np.clip((0.5 + 0.2 * np.tanh(f[t, :2])) * image_size, 4, image_size - 12)).astype(int)
                images[t, r:r + 8, c:c + 8] = 160
                if fail and t >= steps // 2:
                    images[t, :image_size // 3, :image_size // 3] = 250
        ahead = np.minimum(np.arange(steps)[:, None] + np.arange(chunk), steps - 1)
        chunks = f[ahead, -action_dim:] + chunk_rng.normal(0, 0.01, (steps, chunk, action_dim))
        if fail:
            chunks[steps // 2:] += chunk_rng.normal(0, 1.0, (steps - steps // 2, chunk, action_dim))
        out.append(Rollout(features=f, success=not fail, obs=obs, frames=images, action_dim=action_dim,
                           first_success_step=None if fail else steps - 1, seed=seed * 1000 + i,
                           action_chunks=chunks, gripper_dims=(action_dim - 1,)))
    return out


def _altered_from(rollout: Rollout, t: int) -> Rollout:
    """`rollout` with every input from step t on changed (features, observations and frames)."""
    features = rollout.features.copy()
    features[t:] = -3.0 * features[t:] + 5.0
    obs = {k: np.concatenate([v[:t], v[t:] + 5.0]) for k, v in rollout.obs.items()}
    frames = None if rollout.frames is None else np.concatenate([rollout.frames[:t], 255 - rollout.frames[t:]])
    chunks = None if rollout.action_chunks is None else \
        np.concatenate([rollout.action_chunks[:t], -3.0 * rollout.action_chunks[t:] + 5.0])
    return replace(rollout, features=features, obs=obs, frames=frames, action_chunks=chunks, success=False)


def check_detector(detector: type[Detector] | str, *, seed: int = 0, steps: int = 24, rollouts: int = 8,
                   **config) -> list[str]:
    """Run the conformance checks on `detector` (a class or a registered name) configured with
    `config`; returns the names of the checks it passed, raises ConformanceError listing those it
    failed. `steps` and `rollouts` size the synthetic sets (smaller for slow image detectors)."""
    from fgbench.parallel import one_torch_thread
    from fgbench.protocols.common import DetectorOutputError, check_streaming, checked_scores, first_disagreement

    cls = get_detector(detector) if isinstance(detector, str) else detector
    name = cls.name or cls.__name__
    if not (isinstance(cls, type) and issubclass(cls, Detector)):
        raise ConformanceError(f"{name} is not a subclass of fgbench.detector.Detector")
    traits = cls.traits(**config)
    if not isinstance(traits, Traits) or traits.consumes not in CONSUMES:
        raise ConformanceError(f"{name}.traits() returned {traits!r}; return a Traits whose consumes is one of "
                               + ", ".join(repr(c) for c in CONSUMES))
    reason = cls.unavailable_reason(**config)
    if reason is not None:
        raise ConformanceError(f"{name} cannot run here ({reason}); check it with a config that can, e.g. a tiny "
                               "test model")

    frames = traits.consumes == "images"
    train = synthetic_rollouts(rollouts, fail_every=4 if traits.needs_failures else 0, steps=steps, frames=frames,
                               seed=1)
    evaluation = synthetic_rollouts(4, fail_every=2, steps=steps, frames=frames, seed=2)
    failed: dict[str, str] = {}

    def fitted() -> Detector:
        det = cls(seed=seed, **config)
        det.fit(train)
        return det

    def scores_of(det: Detector) -> list[np.ndarray]:
        return [checked_scores(name, "score", r, det.score(r)) for r in evaluation]

    with one_torch_thread():  # as the protocol fits and scores
        fresh = cls(seed=seed, **config)
        if fresh.seed != seed or getattr(fresh, "config", None) != config:
            failed["config"] = (f"the instance has seed={getattr(fresh, 'seed', None)!r}, config="
                                f"{getattr(fresh, 'config', None)!r}; pass seed and **config on to "
                                "super().__init__(seed=seed, **config)")
        shadowed = sorted({f.name for f in fields(Traits)} & set(vars(fresh)))
        if shadowed:
            problem = (f"__init__ sets {shadowed} on the instance, which the protocols never read; override the "
                       "classmethod traits(**config) instead")
            failed["config"] = f"{failed['config']}; and {problem}" if "config" in failed else problem
        try:
            unfitted = [np.asarray(fresh.score(r), dtype=np.float64) for r in evaluation[:1]]
        except FgbenchError:
            unfitted = None  # the clear error asked for
        except Exception as exc:  # noqa: BLE001 - any other exception is the finding
            unfitted = None
            failed["unfitted"] = (f"score() before fit() raised {type(exc).__name__}: {exc}; raise an FgbenchError "
                                  "that says to call fit() first")

        try:
            det = fitted()
        except Exception as exc:  # noqa: BLE001
            on = "successes and failures" if traits.needs_failures else "successes only"
            failed["fit"] = f"fit() on {len(train)} synthetic training rollouts ({on}) raised {type(exc).__name__}: {exc}"
            return _report(name, failed)
        try:
            batch = scores_of(det)
        except DetectorOutputError as exc:
            failed["finite"] = str(exc)
            return _report(name, failed)

        if unfitted is not None and first_disagreement(unfitted[0], batch[0]) is not None:
            failed["unfitted"] = ("score() before fit() returned scores other than after fit(); raise an "
                                  "FgbenchError that says to call fit() first")
        for rollout, scores in zip(evaluation, batch):
            try:
                check_streaming(name, det, rollout, scores, len(rollout))
            except DetectorOutputError as exc:
                failed.setdefault("streaming", str(exc))
            for t in (len(rollout) // 3, 2 * len(rollout) // 3):
                later = np.asarray(det.score(_altered_from(rollout, t)), dtype=np.float64)
                moved = first_disagreement(later[:t], scores[:t])
                if moved is not None and "causal" not in failed:
                    failed["causal"] = (f"changing steps {t}.. of a {len(rollout)}-step rollout changed the score of "
                                        f"step {moved} from {scores[moved]!r} to {later[moved]!r}; a step's score "
                                        "may depend only on the steps up to it")
        again = scores_of(fitted())
        for i, (a, b) in enumerate(zip(batch, again)):
            t = first_disagreement(a, b)
            if t is not None:
                failed["seeded"] = (f"two fits with seed {seed} scored step {t} of rollout {i} {a[t]!r} and {b[t]!r}; "
                                    "derive every random draw from self.seed (np.random.default_rng(self.seed), "
                                    "torch.Generator().manual_seed(self.seed))")
                break
        try:
            reloaded = pickle.loads(pickle.dumps(det))
            for i, (a, b) in enumerate(zip(batch, scores_of(reloaded))):
                t = first_disagreement(a, b)
                if t is not None:
                    failed["pickles"] = (f"after pickling, step {t} of rollout {i} scored {b[t]!r} instead of "
                                         f"{a[t]!r}; keep everything score() needs in picklable attributes")
                    break
        except Exception as exc:  # noqa: BLE001
            failed["pickles"] = (f"pickling the fitted detector failed ({type(exc).__name__}: {exc}); fits are cached "
                                 "as pickles: keep lambdas, open files and generators out of its attributes or "
                                 "implement __getstate__")
    return _report(name, failed)


def _report(name: str, failed: dict[str, str]) -> list[str]:
    if failed:
        lines = "\n".join(f"  - {check}: {why}" for check, why in failed.items())
        raise ConformanceError(f"{name} fails {len(failed)} conformance check(s):\n{lines}")
    return list(CHECKS)


# -- diagnostics: how a feature detector's score behaves, on synthetic trajectories ---------------
DIAGNOSTICS = ("distance_scores", "monotone", "shift_auroc", "jitter_auroc", "context_auroc", "early_max_fraction")


def _context_rollouts(n: int, steps: int, dim: int, context: int, seed: int) -> list[Rollout]:
    """Successes whose first `context` feature dimensions are constant within an episode and vary
    between episodes (an object's pose, a goal); the rest is a smooth random walk."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        f = np.cumsum(rng.normal(0, 0.1, (steps, dim)), 0)
        f[:, :context] = rng.normal(0, 1.0, context)
        out.append(Rollout(features=f.astype(np.float32), success=True, action_dim=2, seed=seed * 1000 + i))
    return out


def diagnose(detector: type[Detector] | str, *, seed: int = 0, episode_steps: int = 60, feature_dim: int = 8,
             context_dims: int = 2, early_steps: int = 16, **config) -> dict:
    """How a detector that reads features [h, a] scores departures from its training successes
    (synthetic: `context_dims` episode-constant dimensions, the rest a random walk), in units of the
    training features' spread σ (per dimension, over all steps):

      distance_scores     the max score of a held-out success shifted by 1, 3, 10, 100 σ from
                          mid-episode on
      monotone            whether those four rise with the distance
      shift_auroc         held-out successes vs the same shifted by a constant 1 σ from mid-episode
      jitter_auroc        ... vs the same with i.i.d. noise of 1 σ per step from mid-episode
      context_auroc       ... vs the same with only the episode-constant dimensions moved by 3 σ
                          (a new context the policy has not seen), for the whole episode
      early_max_fraction  the share of held-out successes whose max falls in their first
                          `early_steps` steps (a start-of-episode artefact when large)

    Returns a dict with those keys. Used by tests/test_diagnostics.py on every feature detector."""
    from sklearn.metrics import roc_auc_score

    cls = get_detector(detector) if isinstance(detector, str) else detector
    steps, dim, context = episode_steps, feature_dim, context_dims
    train = _context_rollouts(30, steps, dim, context, seed)
    held = _context_rollouts(20, steps, dim, context, seed + 1)
    det = cls(seed=seed, **config)
    det.fit(train)
    sigma = np.concatenate([r.features for r in train]).std(0)
    rng = np.random.default_rng(seed + 2)
    half = steps // 2

    def changed(r: Rollout, delta: np.ndarray, start: int = half) -> Rollout:
        f = r.features.astype(np.float64).copy()
        f[start:] += delta
        return replace(r, features=f.astype(np.float32))

    def max_score(r: Rollout) -> float:
        return float(np.max(det.score(r)))

    def auroc(altered: list[Rollout]) -> float:
        base = [max_score(r) for r in held]
        return float(roc_auc_score([0] * len(base) + [1] * len(altered), base + [max_score(r) for r in altered]))

    direction = rng.choice([-1.0, 1.0], dim)
    distances = [max_score(changed(held[0], k * sigma * direction)) for k in (1, 3, 10, 100)]
    early = [int(np.argmax(det.score(r))) < early_steps for r in held]
    context_shift = np.zeros(dim)
    context_shift[:context] = 3 * sigma[:context]
    return {
        "distance_scores": distances,
        "monotone": bool(np.all(np.diff(distances) > 0)),
        "shift_auroc": auroc([changed(r, sigma * rng.choice([-1.0, 1.0], dim)) for r in held]),
        "jitter_auroc": auroc([changed(r, sigma * rng.normal(size=(steps - half, dim))) for r in held]),
        "context_auroc": auroc([changed(r, context_shift * rng.choice([-1.0, 1.0], dim), start=0) for r in held]),
        "early_max_fraction": float(np.mean(early)),
    }
