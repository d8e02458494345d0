"""SimpleNet (Liu et al., CVPR 2023, "SimpleNet: A Simple Network for Image Anomaly Detection and
Localization") on per-step vectors instead of image patches.

Each standardised step x (policy features [h, a] by default, raw low-dim observations with
input="low_dim") passes a feature adaptor, a single linear layer q = G(x) = W x + b. Anomalous
features are synthesised by Gaussian noise in the adapted space,

    q⁻ = q + ε,   ε ~ N(0, σ² I),   σ = `noise_std` (0.015, the paper's value),

and a discriminator D (Linear → BatchNorm1d → LeakyReLU(0.2) → Linear without bias, as in the
reference code) is trained, jointly with the adaptor, with the truncated L1 loss

    L = mean max(0, th⁺ − D(q)) + mean max(0, −th⁻ + D(q⁻)),   th⁺ = 0.5, th⁻ = −0.5,

so normal features are pushed to D ≥ 0.5 and noisy ones to D ≤ −0.5. The score of a step is
−D(G(x)). Every step is scored on its own (no temporal context), so `score(rollout)` is one batched
forward pass and equals streaming.

Where the paper is silent or image-specific: there is no backbone (the input vectors are the
features), so "feature extractor" = the standardisation with the training successes' mean/std; the
discriminator's hidden width follows the reference default rule (⅔ of the input width) with a
floor of 64; the adaptor is initialised with Xavier-normal weights like the reference and trained
with AdamW at 0.1x the discriminator's learning rate, as the reference does.

Deviation from the original: the reference keeps the epoch with the best *test* AUROC. Here the
epoch is chosen on training data only: a fraction of the training successes is held out and the
epoch with the lowest held-out loss L (held-out steps and a fixed draw of their noisy copies) is
kept.

The noise scale: σ = 0.015 is the paper's value for its WideResNet patch features; here it is
applied in the adapted space of standardised inputs, where it lies far inside the spread of unseen
successes, and the discriminator learns next to nothing (its held-out loss stays at chance).
`noise_std="auto"` measures σ on the training successes only: the median distance, in the initial
adapted space, from a held-out training step to its nearest remaining training step, divided by
√dim, so that a synthetic anomaly lies about as far from its source as an unseen success lies from
the training set. Any other σ may be set, but tuned only on training or calibration successes,
never on test rollouts.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch
from sklearn.neighbors import NearestNeighbors
from torch import nn

from fgbench.baselines._features import InputStandardiser, SingleFrameDetector, split_holdout, training_successes
from fgbench.data import Rollout
from fgbench.detector import register_detector
from fgbench.errors import FgbenchError


@dataclass(frozen=True)
class SimpleNetConfig:
    input: str = "features"  # "features" ([h, a]) or "low_dim" (raw observations)
    # σ of the synthetic anomalies in the adapted space (paper: 0.015). "auto" measures it on the
    # training successes: the median distance from a held-out step to its nearest training step,
    # divided by √dim (see the module docstring).
    noise_std: float | str = 0.015
    th: float = 0.5  # th⁺ = th, th⁻ = −th (paper and reference run script: 0.5)
    dsc_hidden: int = 0  # discriminator width; 0 = the reference rule max(64, ⅔ of the input width)
    # optimisation (reference: discriminator Adam lr 2e-4, weight decay 1e-5; adaptor AdamW at 0.1x)
    lr: float = 2e-4
    adaptor_lr_factor: float = 0.1
    weight_decay: float = 1e-5
    batch_size: int = 256  # steps per batch (each with its noisy copy); the reference sees ~10k patches per batch
    epochs: int = 40  # the reference's meta-epochs: the best of these is kept
    passes_per_epoch: int = 4  # the reference's gan_epochs: passes over the data per epoch
    valid_fraction: float = 0.2  # of training trajectories, held out for choosing the epoch
    max_train_steps: int = 50_000  # training steps kept (a seeded subsample beyond that)

    def validate(self) -> None:
        if self.noise_std != "auto" and not (isinstance(self.noise_std, (int, float)) and self.noise_std > 0):
            raise FgbenchError(f"simplenet noise_std must be a positive number or 'auto', got {self.noise_std!r}")
        if self.th < 0:
            raise FgbenchError(f"simplenet th must be non-negative, got {self.th}")
        if self.epochs < 1 or self.passes_per_epoch < 1 or self.batch_size < 2:
            raise FgbenchError("simplenet needs epochs >= 1, passes_per_epoch >= 1 and batch_size >= 2")


def _xavier(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.xavier_normal_(module.weight)


class SimpleNetModel(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.adaptor = nn.Linear(dim, dim)
        self.discriminator = nn.Sequential(nn.Linear(dim, hidden), nn.BatchNorm1d(hidden), nn.LeakyReLU(0.2),
                                           nn.Linear(hidden, 1, bias=False))
        self.apply(_xavier)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Anomaly score −D(G(x)) per row."""
        return -self.discriminator(self.adaptor(x)).squeeze(-1)


@register_detector("simplenet")
class SimpleNet(SingleFrameDetector):
    consumes = "features"  # the default input; `input` chooses (traits)

    def __init__(self, seed: int = 0, **config):
        super().__init__(seed=seed, **config)
        self.cfg = replace(SimpleNetConfig(), **config)
        self.cfg.validate()
        self.inputs = InputStandardiser("simplenet", self.cfg.input)
        self.model: SimpleNetModel | None = None
        self.history: list[dict] = []

    # -- training -------------------------------------------------------------------------------
    def _loss(self, model: SimpleNetModel, x: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, float, float]:
        q = model.adaptor(x)
        d = model.discriminator(torch.cat([q, q + noise])).squeeze(-1)
        d_true, d_fake = d[: len(x)], d[len(x) :]
        th = self.cfg.th
        loss = torch.clamp(th - d_true, min=0).mean() + torch.clamp(d_fake + th, min=0).mean()
        return loss, (d_true >= th).float().mean().item(), (d_fake < -th).float().mean().item()

    def fit(self, train: Sequence[Rollout]) -> None:
        cfg = self.cfg
        successes = training_successes("simplenet", train)
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        gen = torch.Generator().manual_seed(self.seed)
        start = time.perf_counter()
        xs = self.inputs.fit(successes)
        train_idx, valid_idx = split_holdout(len(xs), cfg.valid_fraction, rng)
        x = torch.as_tensor(np.concatenate([xs[i] for i in train_idx]))
        if len(x) > cfg.max_train_steps:
            x = x[np.sort(rng.choice(len(x), cfg.max_train_steps, replace=False))]
        if len(x) < 2:
            raise FgbenchError("simplenet needs at least 2 training steps")
        xv = torch.as_tensor(np.concatenate([xs[i] for i in valid_idx]))
        dim = x.shape[1]
        model = SimpleNetModel(dim, cfg.dsc_hidden or max(64, int(dim // 1.5)))
        sigma = self._auto_sigma(model, x, xv, rng) if cfg.noise_std == "auto" else float(cfg.noise_std)
        self.noise_std = sigma
        noise_v = torch.randn(xv.shape, generator=torch.Generator().manual_seed(self.seed + 1)) * sigma
        opt_d = torch.optim.Adam(model.discriminator.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        opt_g = torch.optim.AdamW(model.adaptor.parameters(), lr=cfg.lr * cfg.adaptor_lr_factor)
        best, best_state = float("inf"), None
        for epoch in range(1, cfg.epochs + 1):
            model.train()
            total, count = 0.0, 0
            for _ in range(cfg.passes_per_epoch):
                order = torch.as_tensor(rng.permutation(len(x)))
                for i in range(0, len(x), cfg.batch_size):
                    idx = order[i : i + cfg.batch_size]
                    if len(idx) < 2:  # a lone step and its noisy copy give degenerate batch-norm statistics
                        continue
                    noise = torch.randn((len(idx), dim), generator=gen) * sigma
                    loss, _, _ = self._loss(model, x[idx], noise)
                    opt_d.zero_grad()
                    opt_g.zero_grad()
                    loss.backward()
                    opt_d.step()
                    opt_g.step()
                    total, count = total + loss.item() * len(idx), count + len(idx)
            model.eval()
            with torch.no_grad():
                vloss, p_true, p_fake = self._loss(model, xv, noise_v)
            self.history.append({"epoch": epoch, "train_loss": total / max(count, 1), "valid_loss": vloss.item(),
                                 "valid_p_true": p_true, "valid_p_fake": p_fake,
                                 "seconds": time.perf_counter() - start})
            if vloss.item() < best:
                best, best_state, self.best_epoch = vloss.item(), copy.deepcopy(model.state_dict()), epoch
        model.load_state_dict(best_state)
        model.eval()
        self.model = model
        self.train_seconds = time.perf_counter() - start

    @torch.no_grad()
    def _auto_sigma(self, model: SimpleNetModel, x: torch.Tensor, xv: torch.Tensor, rng: np.random.Generator) -> float:
        """σ from the spread of unseen successes: median distance, in the initial adapted space, from
        a held-out training step to its nearest remaining training step, per √dim."""
        ref, query = x, xv
        if len(ref) > 20000:
            ref = ref[rng.choice(len(ref), 20000, replace=False)]
        if len(query) > 2000:
            query = query[rng.choice(len(query), 2000, replace=False)]
        ref, query = model.adaptor(ref).numpy(), model.adaptor(query).numpy()
        dist, _ = NearestNeighbors(n_neighbors=1).fit(ref).kneighbors(query)
        sigma = float(np.median(dist)) / np.sqrt(x.shape[1])
        return sigma if sigma > 0 else 0.015

    # -- scoring --------------------------------------------------------------------------------
    @torch.no_grad()
    def _score(self, x: np.ndarray) -> np.ndarray:
        return self.model(torch.as_tensor(x)).double().numpy()

    def _fitted(self) -> bool:
        return self.model is not None
