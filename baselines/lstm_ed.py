"""LSTM-ED (Malhotra et al. 2016, "LSTM-based Encoder-Decoder for Multi-sensor Anomaly Detection").

Input per step is a standardised vector x_t (policy features [h, a] by default, raw low-dim
observations with input="low_dim"). At step t the window of the last l = min(t + 1, L) steps,
x_{t−l+1} … x_t, is read by an encoder LSTM; its final state initialises a decoder LSTM that
reconstructs the window in reverse order:

    x̂_t = W h_D(0) + b,   h_D(0) = h_E(t)         (the last step first, from the encoder's state)
    h_D(k) = LSTM_D(input_k, h_D(k−1)),   x̂_{t−k} = W h_D(k) + b,   k = 1 … l−1

with input_k = x_{t−k+1} (the true previous element, teacher forcing) in training and
input_k = x̂_{t−k+1} (the decoder's own prediction) at inference, as in the paper. Training
minimises Σ_k ‖x_{t−k} − x̂_{t−k}‖² over windows of the training successes, with early stopping on
the same error of held-out training successes (the paper's v_N1).

The error vectors e_k = |x_{t−k} − x̂_{t−k}| of the held-out successes' windows fit Gaussians
N(μ_k, Σ_k) (Ledoit-Wolf shrunk covariance) and the score of step t is

    score_t = 1/l Σ_{k<l} (e_k − μ_k)ᵀ Σ_k⁻¹ (e_k − μ_k),

the mean over the current window of the paper's per-point anomaly score.

Choices where the paper is silent or does not fit a streaming monitor:
  * the paper scores each point once in non-overlapping windows; a monitor needs a score at every
    step, so windows roll (a collections.deque in `step`), the first L−1 steps use the shorter
    window so far, and each step's score aggregates the window it ends (mean over points);
  * one Gaussian per position k in the window instead of one for all points: errors grow with the
    distance k from the encoder's last input, and per-position Gaussians keep every position's
    term on one scale;
    positions count from the window's end, so short windows share the Gaussians of full ones;
  * training samples windows ending at every step, so the short windows of an episode's start are
    trained on too;
  * inputs are standardised with the training successes' mean/std (the paper does not say);
  * the paper picks the threshold on a labelled validation set v_N2 ∪ v_A; fgbench calibrates the
    threshold itself (on successes only), so only the score is defined here.
"""

from __future__ import annotations

import copy
import time
from collections import deque
from dataclasses import asdict, dataclass, replace
from typing import Sequence

import numpy as np
import torch
from sklearn.covariance import LedoitWolf
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence

from fgbench.baselines._features import ChoosesInput, InputStandardiser, split_holdout, training_successes
from fgbench.data import Frame, Rollout
from fgbench.detector import Detector, register_detector
from fgbench.errors import FgbenchError


@dataclass(frozen=True)
class LSTMEDConfig:
    input: str = "features"  # "features" ([h, a]) or "low_dim" (raw observations)
    # 10 steps = 0.5 s at 20 Hz: it reconstructs the synthetic check better than 16 does, and costs
    # 2x10 LSTM steps per streamed step.
    window: int = 10
    hidden: int = 64  # LSTM units (the paper tunes them per data set); enough for ~100-d inputs
    layers: int = 1  # single-layer encoder and decoder, as in most of the paper's experiments
    # optimisation (the paper gives none)
    lr: float = 3e-3  # converges faster than 1e-3 on the synthetic check
    batch_size: int = 64  # windows per step
    steps: int = 1500
    eval_every: int = 100
    patience: int = 5  # evaluations without improvement before stopping
    valid_fraction: float = 0.2  # of training trajectories, held out: early stopping and the Gaussians (v_N1)
    max_valid_windows: int = 20000  # held-out windows used (a seeded subsample beyond that)

    def validate(self) -> None:
        if self.window < 1:
            raise FgbenchError(f"lstm_ed window must be at least 1, got {self.window}")
        if self.hidden < 1 or self.layers < 1:
            raise FgbenchError(f"lstm_ed hidden {self.hidden} and layers {self.layers} must be positive")
        if self.steps < 1 or self.eval_every < 1 or self.batch_size < 1:
            raise FgbenchError("lstm_ed needs steps, eval_every and batch_size >= 1")


class LSTMEncoderDecoder(nn.Module):
    def __init__(self, dim: int, hidden: int, layers: int):
        super().__init__()
        self.encoder = nn.LSTM(dim, hidden, num_layers=layers, batch_first=True)
        self.decoder = nn.LSTM(dim, hidden, num_layers=layers, batch_first=True)
        self.out = nn.Linear(hidden, dim)

    def encode(self, x: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (B, L, D) windows in time order, right-padded; lengths: (B,) -> final (h, c) per window.
        Full windows run as one plain batch; the short ones (an episode's first L−1 steps) packed."""
        full = lengths == x.shape[1]
        if bool(full.all()):
            return self.encoder(x)[1]
        h = x.new_zeros(self.encoder.num_layers, len(x), self.encoder.hidden_size)
        c = torch.zeros_like(h)
        for sel, packed in ((torch.nonzero(full).squeeze(1), False), (torch.nonzero(~full).squeeze(1), True)):
            if len(sel) == 0:
                continue
            xs = x[sel]
            if packed:
                xs = pack_padded_sequence(xs, lengths[sel], batch_first=True, enforce_sorted=False)
            _, (hs, cs) = self.encoder(xs)
            h, c = h.index_copy(1, sel, hs), c.index_copy(1, sel, cs)
        return h, c

    def forward(self, x: torch.Tensor, lengths: torch.Tensor, teacher: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Reconstructions of each window in reverse order and the reversed targets, both (B, l_max, D);
        position k is step t−k of the window ending at t (k >= length is padding)."""
        n, l_max = x.shape[0], int(lengths.max())
        pos = lengths[:, None] - 1 - torch.arange(l_max)[None]  # time index of position k
        target = x[torch.arange(n)[:, None], pos.clamp(min=0)] * (pos >= 0)[..., None]
        h, c = self.encode(x, lengths)
        first = self.out(h[-1])[:, None]
        if l_max == 1:
            return first, target
        if teacher:  # inputs x_t, x_{t-1}, ..., one step behind the outputs
            dec, _ = self.decoder(target[:, :-1], (h, c))
            return torch.cat([first, self.out(dec)], 1), target
        outs = [first]
        for _ in range(1, l_max):
            dec, (h, c) = self.decoder(outs[-1], (h, c))
            outs.append(self.out(dec))
        return torch.cat(outs, 1), target


def _windows(x: torch.Tensor, ends: np.ndarray, L: int, traj: np.ndarray | None = None
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Windows ending at steps `ends`, right-padded to (n, L, D), and their lengths (n,).
    x is one trajectory (T, D), or padded trajectories (N, T, D) indexed by `traj`."""
    starts = np.maximum(ends - L + 1, 0)
    lengths = ends - starts + 1
    idx = torch.as_tensor(starts[:, None] + np.arange(L)[None]).clamp(max=x.shape[-2] - 1)
    valid = torch.as_tensor(np.arange(L)[None] < lengths[:, None])
    win = x[idx] if traj is None else x[torch.as_tensor(traj)[:, None], idx]
    return win * valid[..., None], torch.as_tensor(lengths)


@register_detector("lstm_ed")
class LSTMED(ChoosesInput, Detector):
    consumes = "features"  # the default input; `input` chooses (traits)

    def __init__(self, seed: int = 0, **config):
        super().__init__(seed=seed, **config)
        self.cfg = replace(LSTMEDConfig(), **config)
        self.cfg.validate()
        self.inputs = InputStandardiser("lstm_ed", self.cfg.input)
        self.net: LSTMEncoderDecoder | None = None
        self.history: list[dict] = []

    # -- training -------------------------------------------------------------------------------
    def fit(self, train: Sequence[Rollout]) -> None:
        cfg = self.cfg
        successes = training_successes("lstm_ed", train)
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        start = time.perf_counter()
        xs = [torch.as_tensor(x) for x in self.inputs.fit(successes)]
        train_idx, valid_idx = split_holdout(len(xs), cfg.valid_fraction, rng)
        lengths = np.array([len(xs[i]) for i in train_idx])
        padded = torch.zeros(len(train_idx), int(lengths.max()), xs[0].shape[1])
        for j, i in enumerate(train_idx):
            padded[j, : lengths[j]] = xs[i]
        # fixed held-out windows (every step of the held-out successes, subsampled if many)
        valid = [(xs[i], t) for i in valid_idx for t in range(len(xs[i]))]
        if len(valid) > cfg.max_valid_windows:
            valid = [valid[j] for j in np.sort(rng.choice(len(valid), cfg.max_valid_windows, replace=False))]

        net = LSTMEncoderDecoder(xs[0].shape[1], cfg.hidden, cfg.layers)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        best, best_state, bad = float("inf"), None, 0
        for step in range(1, cfg.steps + 1):
            net.train()
            traj = rng.choice(len(lengths), size=cfg.batch_size, p=lengths / lengths.sum())
            ends = np.floor(rng.random(cfg.batch_size) * lengths[traj]).astype(int)  # uniform over steps
            x, lens = _windows(padded, ends, cfg.window, traj)
            recon, target = net(x, lens, teacher=True)
            loss = self._masked_error(recon, target, lens)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if step % cfg.eval_every == 0 or step == cfg.steps:
                vloss = float(np.mean(np.concatenate(
                    [self._window_sq_errors(net, x_, ends_) for x_, ends_ in self._group(valid)])))
                self.history.append({"step": step, "train_loss": loss.item(), "valid_loss": vloss,
                                     "seconds": time.perf_counter() - start})
                if vloss < best - 1e-6:
                    best, best_state, bad = vloss, copy.deepcopy(net.state_dict()), 0
                else:
                    bad += 1
                    if bad >= cfg.patience:
                        break
        net.load_state_dict(best_state)
        net.eval()
        self.net = net
        self._fit_gaussians(valid)
        self.train_seconds = time.perf_counter() - start

    @staticmethod
    def _masked_error(recon: torch.Tensor, target: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        mask = (torch.arange(recon.shape[1])[None] < lengths[:, None]).float()
        return (((recon - target) ** 2).sum(-1) * mask).sum() / mask.sum()

    @staticmethod
    def _group(valid: list[tuple[torch.Tensor, int]]):
        """Held-out (trajectory, end) pairs grouped per trajectory: [(x, ends array)]."""
        out: dict[int, tuple[torch.Tensor, list[int]]] = {}
        for x, t in valid:
            out.setdefault(id(x), (x, []))[1].append(t)
        return [(x, np.array(ts)) for x, ts in out.values()]

    @torch.no_grad()
    def _errors(self, net: LSTMEncoderDecoder, x: torch.Tensor, ends: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Free-running |x − x̂| of the windows of x ending at `ends`: (n, L, D) and lengths (n,)."""
        net.eval()
        errs, lens = [], []
        for i in range(0, len(ends), 1024):
            win, lengths = _windows(x, ends[i : i + 1024], self.cfg.window)
            recon, target = net(win, lengths, teacher=False)
            e = (recon - target).abs()
            if e.shape[1] < self.cfg.window:
                e = torch.cat([e, e.new_zeros(e.shape[0], self.cfg.window - e.shape[1], e.shape[2])], 1)
            errs.append(e)
            lens.append(lengths)
        return torch.cat(errs), torch.cat(lens)

    def _window_sq_errors(self, net, x, ends) -> np.ndarray:
        e, lengths = self._errors(net, x, ends)
        mask = (torch.arange(e.shape[1])[None] < lengths[:, None]).float()
        return (((e**2).sum(-1) * mask).sum(1) / lengths).numpy()

    def _fit_gaussians(self, valid) -> None:
        """N(μ_k, Σ_k) of the held-out error vectors at each window position k."""
        errs, lens = zip(*[self._errors(self.net, x, ends) for x, ends in self._group(valid)])
        e, lengths = torch.cat(errs).double().numpy(), torch.cat(lens).numpy()
        L, D = self.cfg.window, e.shape[2]
        self.mu = np.zeros((L, D))
        self.precision = np.tile(np.eye(D), (L, 1, 1))
        for k in range(L):
            ek = e[lengths > k, k]
            if len(ek) >= 2:
                model = LedoitWolf().fit(ek)
                self.mu[k], self.precision[k] = model.location_, model.precision_
            elif len(ek) == 1:  # too few held-out windows this long: identity covariance
                self.mu[k] = ek[0]
        self._mu_t = torch.as_tensor(self.mu)
        self._precision_t = torch.as_tensor(self.precision)

    # -- scoring --------------------------------------------------------------------------------
    def _scores_from_errors(self, e: torch.Tensor, lengths: torch.Tensor) -> np.ndarray:
        d = e.double() - self._mu_t[None]
        a = torch.einsum("nki,kij,nkj->nk", d, self._precision_t, d)
        mask = (torch.arange(e.shape[1])[None] < lengths[:, None]).double()
        return ((a * mask).sum(1) / lengths.double()).numpy()

    def _require_fitted(self) -> None:
        if self.net is None:
            raise FgbenchError("lstm_ed is not fitted: call fit() before scoring")

    def reset(self) -> None:
        self._require_fitted()
        self._window: deque = deque(maxlen=self.cfg.window)

    def step(self, frame: Frame) -> float:
        self._window.append(torch.as_tensor(self.inputs.frame(frame)))
        x = torch.stack(list(self._window))
        e, lengths = self._errors(self.net, x, np.array([len(x) - 1]))
        return float(self._scores_from_errors(e, lengths)[0])

    def score(self, rollout: Rollout) -> np.ndarray:
        self._require_fitted()
        x = torch.as_tensor(self.inputs.rollout(rollout))
        if len(x) == 0:
            return np.zeros(0)
        e, lengths = self._errors(self.net, x, np.arange(len(x)))
        return self._scores_from_errors(e, lengths)

    def describe(self) -> dict:
        return asdict(self.cfg)
