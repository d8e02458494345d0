"""Deep SVDD (Ruff et al., ICML 2018, "Deep One-Class Classification") on per-step vectors.

A network φ(·; W) maps each standardised step x (policy features [h, a] by default, raw low-dim
observations with input="low_dim") into a space where the training successes are pulled towards a
fixed centre c:

    one-class:      min_W  1/n Σᵢ ‖φ(xᵢ) − c‖²                         + weight decay λ/2 ‖W‖²
    soft-boundary:  min_{W,R}  R² + 1/(ν n) Σᵢ max(0, ‖φ(xᵢ) − c‖² − R²) + weight decay

    score(x) = ‖φ(x) − c‖²        (one-class)
    score(x) = ‖φ(x) − c‖² − R²   (soft-boundary: > 0 outside the sphere)

Every step is scored on its own (no temporal context), so `score(rollout)` is one batched forward
pass and equals streaming.

As in the paper, φ has no bias terms anywhere and its batch norms are not affine (no learned
shift): a bias would let φ map everything onto c, the trivial minimiser. c is the mean of φ over
an initial forward pass on the training data, with components closer to 0 than eps pushed to ±eps
(eps = 0.1, as in the reference code; a zero component would make the all-zero network optimal in
that coordinate). In the soft-boundary variant R is not learned by gradient: after `warm_up_epochs`
it is set on every mini-batch to the (1 − ν) quantile of the distances ‖φ(x) − c‖, as in the
reference code. The network is initialised from an autoencoder pretrained on the same data
(the paper's setting; `pretrain_epochs=0` switches it off).

Choices where the paper is silent (it has image networks only): φ is a multilayer perceptron
(Linear → BatchNorm1d(affine=False) → leaky ReLU, per hidden layer; the reference LeNets use the
same blocks), sized by `hidden` and `rep_dim`.

Deviations from the original: a fraction of the training successes is held out and the epoch with
the lowest held-out objective is kept (the paper trains a fixed number of epochs and has no model
selection; soft-boundary epochs count only once R is being set); 50 instead of 150 autoencoder
epochs by default (see the config). Inputs are standardised with the training successes' mean/std
(the paper's global contrast normalisation is for images).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch
from torch import nn

from fgbench.baselines._features import InputStandardiser, SingleFrameDetector, split_holdout, training_successes
from fgbench.data import Rollout
from fgbench.detector import register_detector
from fgbench.errors import FgbenchError

OBJECTIVES = ("one-class", "soft-boundary")


@dataclass(frozen=True)
class DeepSVDDConfig:
    input: str = "features"  # "features" ([h, a]) or "low_dim" (raw observations)
    objective: str = "one-class"  # or "soft-boundary"
    nu: float = 0.1  # soft-boundary: the fraction of training steps allowed outside the sphere (reference: 0.1)
    # network: two hidden layers suffice for ~100-d vectors; rep_dim 32 as the reference's MNIST LeNet
    hidden: tuple[int, ...] = (128, 64)
    rep_dim: int = 32
    eps: float = 0.1  # |c_k| < eps is pushed to ±eps (reference code)
    # optimisation: the reference code's MNIST settings (Adam, lr 1e-4, λ 0.5e-6, batch 200,
    # 150 epochs, lr x0.1 at epoch 50; the same for the autoencoder, whose λ is 0.5e-3).
    lr: float = 1e-4
    weight_decay: float = 0.5e-6
    batch_size: int = 200
    epochs: int = 150
    lr_milestone: int = 50  # epoch after which lr drops 10x (0 = never)
    # autoencoder epochs before c is set (0 = random init). Reference: 150; 50 give the same AUROCs
    # on the synthetic check (tests/test_feature_baselines.py's data) at ~0.6x the fit time.
    pretrain_epochs: int = 50
    pretrain_weight_decay: float = 0.5e-3
    warm_up_epochs: int = 10  # soft-boundary: R stays 0 for these epochs (reference code: 10)
    valid_fraction: float = 0.2  # of training trajectories, held out for choosing the epoch
    max_train_steps: int = 50_000  # training steps kept per epoch (a seeded subsample beyond that)

    def validate(self) -> None:
        if self.objective not in OBJECTIVES:
            raise FgbenchError(f"deep_svdd objective {self.objective!r} unknown; choose from {OBJECTIVES}")
        if not 0 < self.nu <= 1:
            raise FgbenchError(f"deep_svdd nu must lie in (0, 1], got {self.nu}")
        if self.epochs < 1 or self.batch_size < 2:
            raise FgbenchError("deep_svdd needs epochs >= 1 and batch_size >= 2 (batch norm needs 2 samples)")
        if self.rep_dim < 1 or any(h < 1 for h in self.hidden):
            raise FgbenchError(f"deep_svdd hidden {self.hidden} and rep_dim {self.rep_dim} must be positive")


def _mlp(sizes: Sequence[int]) -> nn.Sequential:
    """Bias-free MLP: Linear → BatchNorm1d(affine=False) → leaky ReLU between layers, linear output."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b, bias=False))
        if i < len(sizes) - 2:
            layers += [nn.BatchNorm1d(b, eps=1e-4, affine=False), nn.LeakyReLU(0.01)]
    return nn.Sequential(*layers)


class DeepSVDDNet(nn.Module):
    def __init__(self, in_dim: int, hidden: Sequence[int], rep_dim: int):
        super().__init__()
        self.encoder = _mlp([in_dim, *hidden, rep_dim])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder(x)


def _batches(n: int, size: int, rng: np.random.Generator):
    order = rng.permutation(n)
    for i in range(0, n, size):
        idx = order[i : i + size]
        if len(idx) >= 2:  # batch norm cannot train on a single sample
            yield idx


@register_detector("deep_svdd")
class DeepSVDD(SingleFrameDetector):
    consumes = "features"  # the default input; `input` chooses (traits)

    def __init__(self, seed: int = 0, **config):
        super().__init__(seed=seed, **config)
        config = {k: tuple(v) if k == "hidden" else v for k, v in config.items()}
        self.cfg = replace(DeepSVDDConfig(), **config)
        self.cfg.validate()
        self.inputs = InputStandardiser("deep_svdd", self.cfg.input)
        self.net: DeepSVDDNet | None = None
        self.history: list[dict] = []

    # -- training -------------------------------------------------------------------------------
    def fit(self, train: Sequence[Rollout]) -> None:
        cfg = self.cfg
        successes = training_successes("deep_svdd", train)
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        start = time.perf_counter()
        xs = self.inputs.fit(successes)
        train_idx, valid_idx = split_holdout(len(xs), cfg.valid_fraction, rng)
        x = torch.as_tensor(np.concatenate([xs[i] for i in train_idx]))
        if len(x) > cfg.max_train_steps:
            x = x[np.sort(rng.choice(len(x), cfg.max_train_steps, replace=False))]
        xv = torch.as_tensor(np.concatenate([xs[i] for i in valid_idx]))
        if len(x) < 2:
            raise FgbenchError("deep_svdd needs at least 2 training steps")

        net = DeepSVDDNet(x.shape[1], cfg.hidden, cfg.rep_dim)
        if cfg.pretrain_epochs > 0:
            self._pretrain(net, x, rng)
        c = self._init_center(net, x)
        R = 0.0
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        schedule = self._schedule(opt)
        soft = cfg.objective == "soft-boundary"
        best, best_state, best_R = float("inf"), None, 0.0
        for epoch in range(1, cfg.epochs + 1):
            net.train()
            total, count = 0.0, 0
            for idx in _batches(len(x), cfg.batch_size, rng):
                dist = ((net(x[idx]) - c) ** 2).sum(1)
                loss = self._objective(dist, R) if soft else dist.mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                if soft and epoch > cfg.warm_up_epochs:
                    R = float(np.quantile(np.sqrt(dist.detach().numpy()), 1 - cfg.nu))
                total, count = total + loss.item() * len(idx), count + len(idx)
            schedule.step()
            net.eval()
            with torch.no_grad():
                dv = ((net(xv) - c) ** 2).sum(1)
                vloss = (self._objective(dv, R) if soft else dv.mean()).item()
            self.history.append({"epoch": epoch, "train_loss": total / count, "valid_loss": vloss, "R": R,
                                 "seconds": time.perf_counter() - start})
            # soft-boundary: the objective only compares across epochs once R is being set
            selectable = not soft or epoch > cfg.warm_up_epochs or epoch == cfg.epochs
            if selectable and vloss < best:
                best, best_state, best_R, self.best_epoch = vloss, copy.deepcopy(net.state_dict()), R, epoch
        net.load_state_dict(best_state)
        net.eval()
        self.net, self.c, self.R = net, c, best_R
        self.train_seconds = time.perf_counter() - start

    def _objective(self, dist: torch.Tensor, R: float) -> torch.Tensor:
        return R**2 + torch.clamp(dist - R**2, min=0).mean() / self.cfg.nu

    def _pretrain(self, net: DeepSVDDNet, x: torch.Tensor, rng: np.random.Generator) -> None:
        """Bias-free autoencoder (encoder = φ, mirrored decoder), MSE; φ keeps the encoder's weights."""
        cfg = self.cfg
        decoder = _mlp([cfg.rep_dim, *reversed(cfg.hidden), x.shape[1]])
        # the decoder's hidden layers need the nonlinearity after the code as well
        ae = nn.Sequential(net.encoder, nn.BatchNorm1d(cfg.rep_dim, eps=1e-4, affine=False), nn.LeakyReLU(0.01),
                           decoder)
        opt = torch.optim.Adam(ae.parameters(), lr=cfg.lr, weight_decay=cfg.pretrain_weight_decay)
        schedule = self._schedule(opt)
        ae.train()
        for _ in range(cfg.pretrain_epochs):
            for idx in _batches(len(x), cfg.batch_size, rng):
                loss = ((ae(x[idx]) - x[idx]) ** 2).sum(1).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
            schedule.step()

    def _schedule(self, opt):
        milestones = [self.cfg.lr_milestone] if self.cfg.lr_milestone > 0 else []
        return torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=0.1)

    @torch.no_grad()
    def _init_center(self, net: DeepSVDDNet, x: torch.Tensor) -> torch.Tensor:
        net.eval()
        c = torch.cat([net(x[i : i + 4096]) for i in range(0, len(x), 4096)]).mean(0)
        eps = self.cfg.eps
        small = c.abs() < eps
        c[small & (c < 0)] = -eps
        c[small & (c >= 0)] = eps
        return c

    # -- scoring --------------------------------------------------------------------------------
    @torch.no_grad()
    def _score(self, x: np.ndarray) -> np.ndarray:
        dist = ((self.net(torch.as_tensor(x)) - self.c) ** 2).sum(1)
        return (dist - self.R**2).double().numpy()

    def _fitted(self) -> bool:
        return self.net is not None
