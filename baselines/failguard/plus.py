"""FailGuard+: fgbench's own detector on FailGuard's idea, with the weaknesses measured in FailGuard
removed. Success-only training with simulated negatives and the same causal transformer over
standardised [h, a]; what differs, each a switch with its own ablation (`ABLATIONS_PLUS`):

  between_spread  negatives' σ² = σ_traj² + between_spread² (the spread over all training
                  successes is 1 in standardised units): FailGuard's per-trajectory σ is ~0 on
                  dimensions constant within an episode (object pose, goal), so it never perturbs
                  the context that an out-of-distribution episode changes.
  offset_fraction that share of negatives gets one noise draw held over the whole window (a smooth
                  shift) instead of i.i.d. noise per step: i.i.d. noise alone teaches the net to
                  look for jitter and miss a constant offset.
  scale_min/max   each negative's noise is scaled by a factor drawn log-uniformly from
                  [scale_min, scale_max], so negatives cover near and far from the data, not only
                  the thin shell at one σ.
  squash          inputs pass through squash·tanh(x/squash) (standardised units): the net's final
                  LayerNorm makes it blind to scale far from the data (its score fell from 0.98 at
                  1 σ to 0.50 at 100 σ on synthetic trajectories); squashed, a step far away looks
                  like the far edge of the training negatives and keeps a high score.
  pad_start       a window at the start of an episode is padded with copies of its first step, so
                  every window the net sees, in training and scoring, is `window` steps long
                  (short windows scored high and decided many rollouts' maxima).
  phase           > 0: the episode phase t / H (H: the training successes' length) joins [h, a] as
                  one more input, standardised to unit spread and scaled by `phase`, and is
                  perturbed like every other input: a state the successes pass early (the approach)
                  is normal early and novel late (a stall), which a score of the state alone
                  cannot tell apart.
  select_on       "trajectories": early stopping keeps the checkpoint whose held-out training
                  successes' max scores best separate from the same successes with a shift or
                  jitter injected from a random step (trajectory-level, as the benchmark scores),
                  "loss": FailGuard's held-out window loss.
  score_on        "knn": a step's score is 1 - the mean cosine similarity of its window's embedding
                  to its `knn_k` nearest among the training successes' window embeddings (every
                  `knn_stride`-th window, kept with the fitted detector); "head": the BCE head's
                  σ(ŷ), as FailGuard scores. The head learns one boundary around the simulated
                  negatives; the embedding space the contrastive loss shaped also places real
                  failures, which were never simulated, away from every success window.
  distance_weight > 0: the score adds w x the step's Mahalanobis distance in the same inputs, each
                  term divided by its null (the median maximum of a training success scored
                  against the others): the net's embedding, like its head, is bounded far from the
                  data, where a distance keeps rising; set after model selection, which scores
                  the net alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from fgbench.baselines.failguard.detector import FailGuard, FailGuardConfig, _Trajectories
from fgbench.baselines.failguard.net import FailGuardNet
from fgbench.detector import register_detector
from fgbench.errors import FgbenchError

SELECT_ON = ("trajectories", "loss")
SCORE_ON = ("knn", "head")
NULL_FOLDS = 5  # folds by trajectory for the distance term's nulls

ABLATIONS_PLUS: dict[str, dict] = {
    "no_between_spread": {"between_spread": 0.0},
    "no_offsets": {"offset_fraction": 0.0},
    "single_scale": {"scale_max": 1.0},
    "no_start_padding": {"pad_start": False},
    "no_squash": {"squash": 0.0},
    "select_on_loss": {"select_on": "loss"},
    "no_phase": {"phase": 0.0},
    "score_on_head": {"score_on": "head"},
    "no_distance": {"distance_weight": 0.0},
}


@dataclass(frozen=True)
class FailGuardPlusConfig(FailGuardConfig):
    # chosen on a development split (docs/experiments.md, "failguard_plus"), never on test rollouts
    between_spread: float = 0.3
    offset_fraction: float = 0.5
    scale_min: float = 1.0
    scale_max: float = 2.0
    dims_fraction: float = 1.0  # each negative perturbs this share of the dimensions (at least one)
    pad_start: bool = True
    squash: float = 6.0  # inputs pass through squash x tanh(x / squash): far from the data looks like its edge
    distance_weight: float = 0.5  # > 0: adds w x the step's Mahalanobis distance, both terms in units of their null
    phase: float = 1.0  # > 0: the episode phase joins the inputs with this spread (0: off)
    select_on: str = "trajectories"
    validation_copies: int = 2  # perturbed copies of each held-out success per kind (shift, jitter)
    score_on: str = "knn"
    knn_k: int = 5
    knn_stride: int = 2  # consecutive windows are near duplicates: every 2nd one is bank enough

    def validate(self) -> None:
        super().validate()
        if self.noise != "trajectory":
            raise FgbenchError("failguard_plus builds its own noise from the trajectory σ; leave `noise` unset")
        if not 0.0 <= self.offset_fraction <= 1.0 or not 0.0 < self.scale_min <= self.scale_max or \
                self.between_spread < 0.0:
            raise FgbenchError("failguard_plus needs 0 <= offset_fraction <= 1, 0 < scale_min <= scale_max, "
                               "between_spread >= 0")
        if self.phase < 0:
            raise FgbenchError(f"failguard_plus phase must be >= 0 (0: off), got {self.phase}")
        if self.select_on not in SELECT_ON:
            raise FgbenchError(f"failguard_plus select_on {self.select_on!r} unknown; choose from {SELECT_ON}")
        if self.score_on not in SCORE_ON:
            raise FgbenchError(f"failguard_plus score_on {self.score_on!r} unknown; choose from {SCORE_ON}")
        if self.distance_weight < 0:
            raise FgbenchError(f"failguard_plus distance_weight must be >= 0 (0: off), got {self.distance_weight}")
        if self.knn_k < 1 or self.knn_stride < 1:
            raise FgbenchError(f"failguard_plus needs knn_k >= 1 and knn_stride >= 1, got {self.knn_k}, {self.knn_stride}")
        if self.select_on == "trajectories" and not self.use_bce:
            raise FgbenchError("failguard_plus select_on = 'trajectories' scores with the BCE head; keep use_bce")


class _PhasedInputs:
    """An InputStandardiser's standardised inputs with the episode phase appended as a last column:
    `weight` x (t / H - 1/2) x √12, H the longest training success, so t uniform over [0, H)
    has spread `weight`."""

    def __init__(self, inputs, weight: float):
        self.inputs, self.weight, self.horizon = inputs, float(weight), None

    def _phase(self, t: np.ndarray) -> np.ndarray:
        return (self.weight * (np.asarray(t, dtype=np.float64) / self.horizon - 0.5) * math.sqrt(12.0))

    def fit(self, successes) -> None:
        self.inputs.fit(successes)
        self.horizon = max(len(r) for r in successes)

    @property
    def dim(self) -> int:
        return self.inputs.dim + 1

    @property
    def mean(self) -> np.ndarray:  # of the raw inputs (the phase is computed, not standardised)
        return self.inputs.mean

    @property
    def std(self) -> np.ndarray:
        return self.inputs.std

    def rollout(self, rollout) -> np.ndarray:
        x = self.inputs.rollout(rollout)
        return np.concatenate([x, self._phase(np.arange(len(x)))[:, None].astype(x.dtype)], axis=1)

    def frame(self, frame) -> np.ndarray:
        x = self.inputs.frame(frame)
        return np.append(x, self._phase(frame.t).astype(x.dtype))


class _PlusTrajectories(_Trajectories):
    def sample(self, n, rng):
        if not self.cfg.pad_start:
            return super().sample(n, rng)
        W = self.cfg.window
        traj = rng.choice(len(self.feats), size=n, p=self.lengths / self.lengths.sum())
        end = np.array([rng.integers(0, self.lengths[j]) for j in traj])
        x = torch.stack([self.feats[j][np.clip(np.arange(t - W + 1, t + 1), 0, None)] for j, t in zip(traj, end)])
        return x, torch.full((n,), W - 1, dtype=torch.long), torch.as_tensor(traj), torch.as_tensor(end)

    def augment(self, x, last, traj, end, c, gen):
        cfg = self.cfg
        n, W, D = x.shape
        sigma = torch.stack([self.sigma[j] for j in traj.tolist()])[:, None, None, :]  # (n,1,1,D)
        sigma = torch.sqrt(sigma**2 + cfg.between_spread**2)
        lo, hi = math.log(cfg.scale_min), math.log(cfg.scale_max)
        scale = torch.exp(lo + torch.rand((n, c, 1, 1), generator=gen) * (hi - lo))
        jitter = torch.randn((n, c, W, D), generator=gen)
        offset = torch.randn((n, c, 1, D), generator=gen).expand(n, c, W, D)
        held = torch.rand((n, c, 1, 1), generator=gen) < cfg.offset_fraction
        eps = torch.where(held, offset, jitter)
        if cfg.dims_fraction < 1.0:
            chosen = torch.rand((n, c, 1, D), generator=gen) < cfg.dims_fraction
            chosen[..., 0, torch.randint(D, (1,), generator=gen)] = True  # never an unperturbed negative
            eps = eps * chosen
        noisy = x[:, None] + cfg.noise_scale * scale * sigma * eps * self.noise_mask
        valid = (torch.arange(W)[None, :] <= last[:, None]).float()[:, None, :, None]
        return noisy * valid


class _FullWindowNet(FailGuardNet):
    """FailGuard's net for windows that are always `window` steps long (start padding): only the
    last step's output is read, so the last layer is computed there alone (its keys and values
    still see every step). The same function as FailGuardNet's at ~60 % of a training step's cost:
    most of a full-window step went to that layer's queries, feed-forward and their gradients at
    the steps nobody reads."""

    def forward(self, x: torch.Tensor, last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.squash > 0:
            x = self.squash * torch.tanh(x / self.squash)
        length = x.shape[1]
        h = self.input_map(x) + self.position.weight[:length]
        *first, final = self.transformer.layers
        for layer in first:
            h = layer(h, src_mask=self.causal[:length, :length], is_causal=True)
        y = final.norm1(h)  # norm_first, as FailGuardNet builds its layers
        out = h[:, -1:] + final.dropout1(final.self_attn(y[:, -1:], y, y, need_weights=False)[0])
        ff = final.linear2(final.dropout(final.activation(final.linear1(final.norm2(out)))))
        e = self.norm(out + final.dropout2(ff))[:, 0]
        return e, self.head(e).squeeze(-1)


@register_detector("failguard_plus")
class FailGuardPlus(FailGuard):
    ablations = ABLATIONS_PLUS
    _config_class = FailGuardPlusConfig
    _trajectories = _PlusTrajectories

    def __init__(self, seed: int = 0, **config):
        super().__init__(seed=seed, **config)
        if self.cfg.phase > 0:
            self.inputs = _PhasedInputs(self.inputs, self.cfg.phase)

    def _make_net(self, feature_dim: int):
        net_class = _FullWindowNet if self.cfg.pad_start else FailGuardNet
        return net_class(self.inputs.dim, self.cfg, squash=self.cfg.squash)  # with the phase, if any

    def fit(self, train) -> None:
        self._bank = self._distance = None  # model selection, inside FailGuard.fit, scores with the net alone
        super().fit(train)
        successes = [r for r in train if r.success]
        windows = [self._windows(r) for r in successes]  # the net's own scores: no bank or distance yet
        embeddings = [torch.cat(parts) for parts, _ in windows]
        if self.cfg.score_on == "knn":
            self._bank = self._bank_of(embeddings)
        if self.cfg.distance_weight > 0:
            self._fit_distance(successes, embeddings, [scores for _, scores in windows])

    def _bank_of(self, embeddings: list[torch.Tensor]) -> torch.Tensor:
        return torch.nn.functional.normalize(torch.cat([e[:: self.cfg.knn_stride] for e in embeddings]), dim=-1)

    def _knn(self, e: torch.Tensor, bank: torch.Tensor) -> torch.Tensor:
        similarity = torch.nn.functional.normalize(e, dim=-1) @ bank.T
        return 1 - similarity.topk(min(self.cfg.knn_k, len(bank)), dim=-1).values.mean(-1)

    def _score_embeddings(self, e: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        if getattr(self, "_bank", None) is None:
            return super()._score_embeddings(e, logits)
        return self._knn(e, self._bank)

    # -- the distance term ----------------------------------------------------------------------
    def _fit_distance(self, successes, embeddings: list[torch.Tensor], head_scores: list[np.ndarray]) -> None:
        """The Mahalanobis distance (Ledoit-Wolf) in the net's inputs, and the nulls that put it and
        the net's score in the same units: each one's median, over the training successes, of a
        success's maximum when it is scored against the other successes only (`NULL_FOLDS` folds
        by trajectory; the head's null is in-sample, the head having been trained on all of them)."""
        from sklearn.covariance import LedoitWolf

        x = [self.inputs.rollout(r).astype(np.float64) for r in successes]
        folds = np.arange(len(successes)) % min(NULL_FOLDS, len(successes))
        learned_max, distance_max = np.zeros(len(successes)), np.zeros(len(successes))
        for fold in np.unique(folds):
            rest = np.flatnonzero(folds != fold)
            model = LedoitWolf().fit(np.concatenate([x[j] for j in rest]))
            bank = self._bank_of([embeddings[j] for j in rest]) if self._bank is not None else None
            for j in np.flatnonzero(folds == fold):
                distance_max[j] = np.sqrt(model.mahalanobis(x[j])).max()
                learned_max[j] = float(self._knn(embeddings[j], bank).max()) if bank is not None else head_scores[j].max()
        self._distance = (LedoitWolf().fit(np.concatenate(x)), max(float(np.median(learned_max)), 1e-12),
                          max(float(np.median(distance_max)), 1e-12))

    def _with_distance(self, learned: np.ndarray, f: np.ndarray) -> np.ndarray:
        """(T,) the net's scores of standardised steps `f` (T, D), with the distance term if fitted:
        learned / its null + distance_weight x Mahalanobis distance / its null."""
        if getattr(self, "_distance", None) is None:
            return learned
        model, learned_null, distance_null = self._distance
        distance = np.sqrt(model.mahalanobis(np.asarray(f, dtype=np.float64)))
        return learned / learned_null + self.cfg.distance_weight * distance / distance_null

    # -- model selection ------------------------------------------------------------------------
    def _selection_criterion(self, net, valid: _Trajectories, record: dict) -> float:
        if self.cfg.select_on == "loss":
            return record["valid_loss"]
        from sklearn.metrics import roc_auc_score

        successes, perturbed = [], []
        rng = torch.Generator().manual_seed(self.seed + 3)
        for f in valid.feats:
            sigma = torch.sqrt(f.std(0, unbiased=False) ** 2 + self.cfg.between_spread**2) * valid.noise_mask
            successes.append(self._windows_of(net, f)[1].max())
            for _ in range(self.cfg.validation_copies):
                onset = int(torch.randint(len(f), (1,), generator=rng))
                for held in (True, False):  # a shift held from the onset on, and jitter
                    noise = torch.randn((1 if held else len(f) - onset, f.shape[1]), generator=rng) * sigma
                    g = f.clone()
                    g[onset:] += noise
                    perturbed.append(self._windows_of(net, g)[1].max())
        y = np.r_[np.zeros(len(successes)), np.ones(len(perturbed))]
        auroc = roc_auc_score(y, np.r_[successes, perturbed])
        record["valid_trajectory_auroc"] = float(auroc)
        return -auroc

    # -- scoring --------------------------------------------------------------------------------
    @torch.no_grad()
    def _windows_of(self, net, f: torch.Tensor) -> tuple[list[torch.Tensor], np.ndarray]:
        if not self.cfg.pad_start:
            parts, scores = super()._windows_of(net, f)
            return parts, self._with_distance(scores, f.numpy())
        W = self.cfg.window
        padded = torch.cat([f[:1].expand(W - 1, -1), f])
        windows = padded.unfold(0, W, 1).permute(0, 2, 1)  # (T, W, D): the window ending at each step
        parts, scores = [], []
        for i in range(0, len(windows), 256):
            chunk = windows[i : i + 256]
            e, logit = net(chunk, torch.full((len(chunk),), W - 1))
            parts.append(e)
            scores.append(self._score_embeddings(e, logit).numpy())
        return parts, self._with_distance(np.concatenate(scores), f.numpy())

    @torch.no_grad()
    def step(self, frame) -> float:
        if not self.cfg.pad_start:
            return float(self._with_distance(np.array([super().step(frame)]), self.inputs.frame(frame)[None])[0])
        x = self.inputs.frame(frame)
        if not self._window:  # the first step stands in for the steps before the episode
            self._window.extend([x] * (self.cfg.window - 1))
        self._window.append(x)
        e, logit = self._online(torch.from_numpy(np.stack(self._window))[None], torch.tensor([self.cfg.window - 1]))
        return float(self._with_distance(self._score_embeddings(e, logit).numpy(), x[None])[0])

    def figures(self, context) -> list:
        """None of its own: FailGuard's Figures 5 and 7 show FailGuard's noise, not this detector's."""
        return []
