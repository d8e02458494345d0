"""FailGuard the detector: its config, the sampler of training windows and their simulated
negatives (`_Trajectories`), training with early stopping on held-out training successes, and
streaming/batch scoring. The method is described in the package docstring."""

from __future__ import annotations

import copy
import math
import time
import warnings
from collections import deque
from dataclasses import asdict, dataclass, replace
from typing import TYPE_CHECKING, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from fgbench.baselines._features import InputStandardiser
from fgbench.baselines.failguard.ablations import ABLATIONS
from fgbench.baselines.failguard.net import FailGuardNet, infonce_loss, supcon_loss
from fgbench.data import Frame, Rollout
from fgbench.detector import Detector, register_detector
from fgbench.errors import FgbenchError

if TYPE_CHECKING:
    from fgbench.figures import FigureContext, FigureEntry

NOISE_KINDS = ("trajectory", "fixed_large", "fixed_small", "timestep", "uniform", "laplace")
CONTRASTIVE_KINDS = ("supcon", "infonce", "none")
TRAIN_ON = ("successes", "all_trajectories", "mixed")


@dataclass(frozen=True)
class FailGuardConfig:
    # model (paper, appendix C: hidden_dim 512, 4 layers x 8 heads; 6 layers for the real robot)
    hidden_dim: int = 512
    layers: int = 4
    heads: int = 8
    ffn_dim: int = 2048
    dropout: float = 0.1
    # 32 steps = 1.6 s at 20 Hz: long enough to see a grasp or a slip unfold, short enough that a
    # step costs ~20 ms on one CPU thread at the paper's size (DESIGN §4).
    window: int = 32
    # augmentation
    negatives_per_positive: int = 4  # c: 4 gives the contrastive term several negatives per anchor at 5x the batch
    noise: str = "trajectory"
    noise_scale: float = 1.0  # multiplies σ (1.0 = the paper)
    fixed_sigma_large: float = 1.0  # "fixed large noise" ablation, in standardised units
    fixed_sigma_small: float = 0.1  # "fixed small noise" ablation
    augment_actions: bool = True  # noise on [h, a] (Fig. 1); False = on h only (§4.2's wording)
    # loss
    contrastive: str = "supcon"
    # The paper gives no temperature. 0.5, because at 0.1 a small model's embedding collapsed
    # (all cosines -> 0.93) and its BCE head stayed at chance (measured on synthetic trajectories).
    temperature: float = 0.5
    alpha: float = 1.0  # weight of the BCE term
    use_bce: bool = True
    train_on: str = "successes"
    # optimisation (paper: Adam, lr 1e-4, weight decay 0.01)
    lr: float = 1e-4
    weight_decay: float = 0.01
    batch_size: int = 64  # positive windows per step (each with c negatives)
    steps: int = 2000
    eval_every: int = 200
    patience: int = 4  # evaluations without improvement before stopping
    valid_fraction: float = 0.2  # of training trajectories, held out for model selection

    def validate(self) -> None:
        if self.noise not in NOISE_KINDS:
            raise FgbenchError(f"failguard noise {self.noise!r} unknown; choose from {NOISE_KINDS}")
        if self.contrastive not in CONTRASTIVE_KINDS:
            raise FgbenchError(f"failguard contrastive {self.contrastive!r} unknown; choose from {CONTRASTIVE_KINDS}")
        if self.train_on not in TRAIN_ON:
            raise FgbenchError(f"failguard train_on {self.train_on!r} unknown; choose from {TRAIN_ON}")
        if self.contrastive == "none" and not self.use_bce:
            raise FgbenchError("failguard needs at least one loss term (contrastive or BCE)")
        if self.hidden_dim % self.heads:
            raise FgbenchError(f"hidden_dim {self.hidden_dim} must be divisible by heads {self.heads}")



class _Trajectories:
    """Standardised training trajectories, with what each noise kind needs precomputed."""

    def __init__(self, feats: list[np.ndarray], labels: list[int], cfg: FailGuardConfig, k_hidden: int):
        self.feats = [torch.as_tensor(f, dtype=torch.float32) for f in feats]
        self.labels = labels  # 0 success (positive), 1 real failure (oracle only)
        self.cfg = cfg
        self.sigma = [f.std(0, unbiased=False) for f in self.feats]  # per trajectory, per dimension
        dim = self.feats[0].shape[1]
        self.noise_mask = torch.ones(dim)
        if not cfg.augment_actions:
            self.noise_mask[k_hidden:] = 0.0
        if cfg.noise == "timestep":  # σ_kt over trajectories at the same step index (ablation)
            longest = max(len(f) for f in self.feats)
            padded = torch.full((len(self.feats), longest, dim), float("nan"))
            for i, f in enumerate(self.feats):
                padded[i, : len(f)] = f
            mean = torch.nanmean(padded, 0)
            self.sigma_t = torch.sqrt(torch.nanmean((padded - mean) ** 2, 0)).nan_to_num(0.0)
        # sample windows in proportion to trajectory length
        self.lengths = np.array([len(f) for f in self.feats])

    def sample(self, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """n windows: (n, W, D) right-padded, last index, trajectory index, end step."""
        W = self.cfg.window
        traj = rng.choice(len(self.feats), size=n, p=self.lengths / self.lengths.sum())
        end = np.array([rng.integers(0, self.lengths[j]) for j in traj])
        x = torch.zeros(n, W, self.feats[0].shape[1])
        last = torch.zeros(n, dtype=torch.long)
        for i, (j, t) in enumerate(zip(traj, end)):
            start = max(0, t - W + 1)
            win = self.feats[j][start : t + 1]
            x[i, : len(win)] = win
            last[i] = len(win) - 1
        return x, last, torch.as_tensor(traj), torch.as_tensor(end)

    def augment(self, x: torch.Tensor, last: torch.Tensor, traj: torch.Tensor, end: torch.Tensor, c: int,
                gen: torch.Generator) -> torch.Tensor:
        """c noisy copies of each window: (n, c, W, D)."""
        cfg = self.cfg
        n, W, D = x.shape
        if cfg.noise in ("trajectory", "uniform", "laplace"):
            sigma = torch.stack([self.sigma[j] for j in traj.tolist()])[:, None, None, :]  # (n,1,1,D)
        elif cfg.noise == "fixed_large":
            sigma = torch.full((n, 1, 1, D), cfg.fixed_sigma_large)
        elif cfg.noise == "fixed_small":
            sigma = torch.full((n, 1, 1, D), cfg.fixed_sigma_small)
        else:  # timestep: σ at each window step's own episode step index
            steps = (end[:, None] - last[:, None] + torch.arange(W)[None]).clamp(0, len(self.sigma_t) - 1)
            sigma = self.sigma_t[steps][:, None]  # (n,1,W,D)
        shape = (n, c, W, D)
        if cfg.noise == "uniform":  # same variance: U(-√3σ, √3σ)
            eps = (torch.rand(shape, generator=gen) * 2 - 1) * math.sqrt(3.0)
        elif cfg.noise == "laplace":  # same variance: Laplace(0, σ/√2)
            # inverse CDF on u in (-1/2, 1/2): torch.rand can return 0, whose u = -1/2 gives log(0) = -inf
            u = (torch.rand(shape, generator=gen) - 0.5).clamp(min=-0.5 + 2.0 ** -24)
            eps = -torch.sign(u) * torch.log1p(-2 * u.abs()) / math.sqrt(2.0)
        else:
            eps = torch.randn(shape, generator=gen)
        noisy = x[:, None] + cfg.noise_scale * sigma * eps * self.noise_mask
        valid = (torch.arange(W)[None, :] <= last[:, None]).float()[:, None, :, None]
        return noisy * valid  # keep the padding zero


@register_detector("failguard")
class FailGuard(Detector):
    consumes = "features"
    ablations = ABLATIONS
    _config_class = FailGuardConfig

    def __init__(self, seed: int = 0, **config):
        super().__init__(seed=seed, **config)
        self.cfg = replace(self._config_class(), **config)
        self.cfg.validate()
        self.inputs = InputStandardiser(self.name, "features")  # float32 out, like the net
        self.net: FailGuardNet | None = None
        self.history: list[dict] = []

    @classmethod
    def traits(cls, **config):
        # the oracle ablations train on real failures too
        oracle = config.get("train_on", FailGuardConfig.train_on) in ("all_trajectories", "mixed")
        return replace(super().traits(**config), needs_failures=oracle)

    # -- training -------------------------------------------------------------------------------
    def _standardise_fit(self, successes: Sequence[Rollout]) -> None:
        """The standardisation alone (fit's first step; the latency benchmarks time untrained nets)."""
        self.inputs.fit(successes)

    def _standardise(self, f: np.ndarray) -> np.ndarray:
        """Raw features (..., D) standardised with the training successes' statistics, float32."""
        return self.inputs.apply(f)

    def fit(self, train: Sequence[Rollout]) -> None:
        cfg = self.cfg
        successes = [r for r in train if r.success]
        failures = [r for r in train if not r.success]
        if len(successes) < 2:
            raise FgbenchError(f"failguard needs at least 2 training successes, got {len(successes)}")
        if cfg.train_on == "mixed" and not failures:
            raise FgbenchError("the mixed-data oracle needs real failures in the training rollouts")
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        gen = torch.Generator().manual_seed(self.seed)
        self._standardise_fit(successes)
        self.k_hidden = train[0].features.shape[1] - train[0].action_dim

        positives = list(successes) + (failures if cfg.train_on == "all_trajectories" else [])
        order = rng.permutation(len(positives))
        n_valid = max(1, int(round(cfg.valid_fraction * len(positives))))
        valid_idx, train_idx = order[:n_valid], order[n_valid:]
        std = lambda rs: [self.inputs.rollout(r) for r in rs]  # noqa: E731
        windows = self._trajectories
        pos_train = windows(std([positives[i] for i in train_idx]), [0] * len(train_idx), cfg, self.k_hidden)
        pos_valid = windows(std([positives[i] for i in valid_idx]), [0] * len(valid_idx), cfg, self.k_hidden)
        real_fail = windows(std(failures), [1] * len(failures), cfg, self.k_hidden) if cfg.train_on == "mixed" else None

        net = self._make_net(train[0].features.shape[1])
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        # a fixed validation batch: held-out successes and their augmentations
        vgen = torch.Generator().manual_seed(self.seed + 1)
        vrng = np.random.default_rng(self.seed + 1)
        vbatch = self._batch(pos_valid, None, 128, vrng, vgen)

        best, best_state, bad = float("inf"), None, 0
        start = time.perf_counter()
        for step in range(1, cfg.steps + 1):
            net.train()
            loss, _ = self._loss(net, *self._batch(pos_train, real_fail, cfg.batch_size, rng, gen))
            opt.zero_grad()
            loss.backward()
            opt.step()
            if step % cfg.eval_every == 0 or step == cfg.steps:
                net.eval()
                with torch.no_grad():
                    vloss, vacc = self._loss(net, *vbatch)
                    record = {"step": step, "train_loss": loss.item(), "valid_loss": vloss.item(),
                              "valid_accuracy": vacc}
                    criterion = self._selection_criterion(net, pos_valid, record)
                self.history.append({**record, "seconds": time.perf_counter() - start})
                if criterion < best - 1e-4:  # NaN never improves
                    best, best_state, bad = criterion, copy.deepcopy(net.state_dict()), 0
                else:
                    bad += 1
                    if bad >= cfg.patience:
                        break
        if best_state is not None:  # else every evaluation was NaN: keep the last weights (history says so)
            net.load_state_dict(best_state)
        net.eval()
        self.net = net
        self._online = None  # traced again from the new weights at the next reset()
        if not cfg.use_bce:  # score by distance to the success prototype (the head was never trained)
            with torch.no_grad():
                x, last, *_ = pos_train.sample(1024, np.random.default_rng(self.seed + 2))
                self.prototype = F.normalize(F.normalize(net(x, last)[0], dim=-1).mean(0), dim=0)
        self.train_seconds = time.perf_counter() - start

    _trajectories = _Trajectories  # the training-window sampler and its negatives

    def _make_net(self, feature_dim: int) -> FailGuardNet:
        return FailGuardNet(feature_dim, self.cfg)

    def _selection_criterion(self, net, valid: _Trajectories, record: dict) -> float:
        """What early stopping minimises: the held-out windows' loss."""
        return record["valid_loss"]

    def _batch(self, pos: _Trajectories, real_fail: _Trajectories | None, n: int, rng, gen):
        c = self.cfg.negatives_per_positive
        x, last, traj, end = pos.sample(n, rng)
        neg = pos.augment(x, last, traj, end, c, gen).flatten(0, 1)
        neg_last = last.repeat_interleave(c)
        if real_fail is not None:  # oracle: real failure windows join the negatives
            fx, flast, *_ = real_fail.sample(n, rng)
            neg, neg_last = torch.cat([neg, fx]), torch.cat([neg_last, flast])
        return x, last, neg, neg_last

    def _loss(self, net, x, last, neg, neg_last):
        cfg = self.cfg
        c = cfg.negatives_per_positive
        e, logits = net(torch.cat([x, neg]), torch.cat([last, neg_last]))
        n = len(x)
        labels = torch.cat([torch.zeros(n), torch.ones(len(neg))])
        loss = torch.zeros(())
        if cfg.use_bce:  # mean over each class, so c negatives per positive do not swamp the positives
            bce = F.binary_cross_entropy_with_logits(logits, labels, reduction="none")
            loss = loss + cfg.alpha * 0.5 * (bce[:n].mean() + bce[n:].mean())
        if cfg.contrastive == "supcon":
            loss = loss + supcon_loss(e, labels, cfg.temperature)
        elif cfg.contrastive == "infonce":
            loss = loss + infonce_loss(e[:n], e[n : n + n * c].view(n, c, -1), cfg.temperature)
        accuracy = ((logits > 0).float() == labels).float().mean().item()
        return loss, accuracy

    # -- scoring --------------------------------------------------------------------------------
    def _score_embeddings(self, e: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        if self.cfg.use_bce:
            return torch.sigmoid(logits)
        return (1 - F.normalize(e, dim=-1) @ self.prototype) / 2

    def reset(self) -> None:
        if self.net is None:
            raise FgbenchError("failguard is not fitted: call fit() before scoring")
        self._window: deque = deque(maxlen=self.cfg.window)
        if getattr(self, "_online", None) is None:
            self._online = self._trace_online()

    def _trace_online(self):
        """The net over one full window, traced once with TorchScript for the control loop: at batch
        1 the eager module's per-op Python dispatch, not arithmetic, is most of a step (traced:
        ~1/3 of the time, identical outputs; measured by benchmarks/test_detector_latency.py).
        A window shorter than W is right-padded, which the causal mask keeps from leaking."""
        net = self.net.eval()
        example = (torch.zeros(1, self.cfg.window, net.input_map.in_features), torch.tensor([0]))
        try:
            with warnings.catch_warnings(), torch.no_grad():
                warnings.simplefilter("ignore")  # torch.jit is deprecated in favour of torch.compile,
                return torch.jit.trace(net, example)  # which needs a compiler toolchain here
        except Exception:  # a torch without TorchScript: the eager module computes the same
            return net

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_online", None)  # a traced function does not pickle; reset() traces it again
        return state

    @torch.no_grad()
    def step(self, frame: Frame) -> float:
        self._window.append(self.inputs.frame(frame))
        n = len(self._window)
        x = torch.zeros(1, self.cfg.window, self.inputs.dim)
        x[0, :n] = torch.from_numpy(np.stack(self._window))
        e, logit = self._online(x, torch.tensor([n - 1]))
        return float(self._score_embeddings(e, logit)[0])

    def score(self, rollout: Rollout) -> np.ndarray:
        return self._windows(rollout)[1]

    def embeddings(self, rollout: Rollout) -> tuple[np.ndarray, np.ndarray]:
        """The embedding e (T, hidden_dim) of the window ending at every step, and the scores (T,):
        the windows `score` scores (e is what enters the logit head)."""
        parts, scores = self._windows(rollout)
        return torch.cat(parts).numpy(), scores

    @torch.no_grad()
    def _windows(self, rollout: Rollout) -> tuple[list[torch.Tensor], np.ndarray]:
        if self.net is None:
            raise FgbenchError(f"{self.name} is not fitted: call fit() before scoring")
        return self._windows_of(self.net, torch.as_tensor(self.inputs.rollout(rollout)))

    @torch.no_grad()
    def _windows_of(self, net: FailGuardNet, f: torch.Tensor) -> tuple[list[torch.Tensor], np.ndarray]:
        """The windows ending at every step of standardised features f (T, D), all at once: the
        first W steps share one causal pass; later steps need their own window (positions restart
        at 0 for every window, as in streaming). -> embeddings in step order (in parts), scores."""
        T, W = len(f), self.cfg.window
        scores = np.empty(T)
        head = f[: min(W, T)][None]
        e = net.embed_all(head)[0]
        parts = [e]
        scores[: min(W, T)] = self._score_embeddings(e, net.head(e).squeeze(-1)).numpy()
        if T > W:
            windows = f.unfold(0, W, 1).permute(0, 2, 1)[1:]  # windows ending at W .. T-1
            for i in range(0, len(windows), 256):
                chunk = windows[i : i + 256]
                e, logit = net(chunk, torch.full((len(chunk),), W - 1))
                parts.append(e)
                scores[W + i : W + i + len(chunk)] = self._score_embeddings(e, logit).numpy()
        return parts, scores

    def figures(self, context: FigureContext) -> list[FigureEntry]:
        """The paper's Figures 5 (embeddings t-SNE) and 7 (the noise shell) for `fgbench report`."""
        from fgbench.baselines.failguard.figures import failguard_figures

        return failguard_figures(self, context)

    def describe(self) -> dict:
        return asdict(self.cfg)
