"""Behaviour-cloning policies with the encoder/decoder split FailGuard needs.

    h = encode(obs)      the policy's hidden state (K dims), what FailGuard and the feature-level
                         baselines read, together with
    a = decode(h)        the action (tanh-bounded, as the OSC_POSE controller takes it).

Two policy classes (`PolicyConfig.policy_class`), both over the same inputs:
    bc      an MLP encoder: h depends on the current observation only.
    bc_rnn  robomimic's BC-RNN: an LSTM over the observation sequence, h its top layer's output.
            As in robomimic, it trains on `seq_len`-step windows of the demos starting from a zero
            state, and at run time its state is carried from step to step and reset at the episode
            start and every `seq_len` steps, so a rollout sees the state lengths it was trained on.
            The decoder is a linear head on h (robomimic's default actor has no hidden layers).

Action chunks (`PolicyConfig.action_chunk` = k > 1), ACT's chunking (Zhao et al., RSS 2023): the
deterministic head predicts the next k actions from h, trained on the demos' next k actions (the
episode's last action repeated past its end, as robomimic pads its windows). The policy still
runs every step; the action it executes is ACT's temporal ensemble, the mean of the predictions
made for this step over the last k steps, weighted exp(chunk_decay x age) (ACT's w_i = exp(-m i)
with i = 0 the oldest). So a is no longer a function of h_t alone: the features (h_t, a_t) hold
the executed action, and decode(h) is the step's own first prediction.

Inputs:
low_dim: robomimic's low-dim keys, standardised with the demos' statistics.
image:   per camera a small conv trunk with spatial softmax (keypoints), concatenated with the
         standardised proprioception, then an MLP. It is smaller than robomimic's ResNet-18 trunk
         because that trunk trains too slowly on two CPU cores to be rerun by users.
         Trained on the action loss alone, the trunk does not learn where the object is, because
         proprioception alone fits the demos' actions well (docs/experiments.md). `aux_keys` adds a
         training-only linear head that predicts privileged state (the demos' `object` obs) from
         the encoder's input, so the keypoints must locate the object; the head is not used at run
         time and h, a are unchanged in meaning.
A checkpoint holds config, normalisation statistics and weights in one file.
"""

from __future__ import annotations

import copy
import io
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fgbench.cache import atomic_path
from fgbench.errors import FgbenchError
from fgbench.hdf5io import Episode


@dataclass(frozen=True)
class PolicyConfig:
    task: str
    modality: str
    obs_keys: tuple[str, ...]  # low-dim keys (proprioception, and object state for low_dim)
    policy_class: str = "bc"  # "bc" (MLP) or "bc_rnn" (LSTM); see the module docstring
    image_keys: tuple[str, ...] = ()
    action_dim: int = 7
    encoder_sizes: tuple[int, ...] = (256, 256)
    hidden_dim: int = 128  # K: size of h
    decoder_sizes: tuple[int, ...] = (256,)
    conv_channels: tuple[int, ...] = (32, 64, 64)
    image_size: int = 84
    steps: int = 4000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.0
    shift_augment: int = 4  # pixels of random shift for image policies (0 = off)
    seed: int = 0
    # privileged low-dim keys predicted from the encoder's input during training only (see above)
    aux_keys: tuple[str, ...] = ()
    aux_weight: float = 1.0  # weight of the auxiliary loss (standardised MSE) beside the action MSE
    lr_schedule: str = "constant"  # or "cosine": the learning rate decays to 0 over the steps
    # Checkpoint selection, robomimic's practice: keep the weights of the last `select_candidates`
    # checkpoints, `select_every` steps apart and ending at the last step, roll each out
    # `select_rollouts` times in-domain on seeds no evaluation uses (fgbench.pipeline.SELECTION_SEED),
    # and keep the one that succeeds most. select_every = 0 keeps the last step. Counting back from
    # the end keeps a task file's selection meaningful when a call overrides `steps`.
    select_every: int = 0
    select_candidates: int = 3
    select_rollouts: int = 20
    # bc_rnn only: LSTM layers, and the training windows' length = the run-time reset interval
    rnn_layers: int = 2
    seq_len: int = 10
    action_chunk: int = 1  # k: actions predicted per step; k > 1 executes ACT's temporal ensemble
    chunk_decay: float = 0.01  # ACT's m: a prediction's weight grows as exp(m x its age in steps)

    def __post_init__(self):
        if self.policy_class not in POLICY_CLASSES:
            raise FgbenchError(f"policy_class {self.policy_class!r} is not one of {tuple(POLICY_CLASSES)}; "
                               "set it in the task file's [policy.<modality>] table or the profile's policy_config")
        if self.lr_schedule not in LR_SCHEDULES:
            raise FgbenchError(f"lr_schedule {self.lr_schedule!r} is not one of {LR_SCHEDULES}")
        for name in ("select_every", "select_candidates", "select_rollouts"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < (0 if name == "select_every" else 1):
                raise FgbenchError(f"{name} must be an integer >= {0 if name == 'select_every' else 1} (got {value!r})")
        if not isinstance(self.action_chunk, int) or self.action_chunk < 1:
            raise FgbenchError(f"action_chunk must be an integer >= 1 (1: no chunking; got {self.action_chunk!r})")

    def hashed(self) -> dict:
        """What cache keys hash: every field, except the ones added after policies were cached
        while they are off (auxiliary loss, schedule, selection), so those policies keep their keys."""
        d = asdict(self)
        if not self.aux_keys:
            del d["aux_keys"], d["aux_weight"]
        if self.lr_schedule == "constant":
            del d["lr_schedule"]
        if not self.select_every:
            del d["select_every"], d["select_candidates"], d["select_rollouts"]
        if self.policy_class == "bc":
            del d["policy_class"], d["rnn_layers"], d["seq_len"]
        if self.action_chunk == 1:
            del d["action_chunk"], d["chunk_decay"]
        return d

    @property
    def candidate_steps(self) -> tuple[int, ...]:
        """The steps whose weights checkpoint selection compares, ascending (always the last one)."""
        if not self.select_every:
            return (self.steps,)
        steps = (self.steps - i * self.select_every for i in range(self.select_candidates))
        return tuple(sorted(s for s in steps if s >= 1))


LR_SCHEDULES = ("constant", "cosine")


class SpatialSoftmax(nn.Module):
    """Feature maps -> expected (x, y) image coordinates of each channel's soft-argmax."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        attn = F.softmax(x.flatten(2), dim=-1).view(n, c, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        ex = (attn.sum(2) * xs).sum(-1)
        ey = (attn.sum(3) * ys).sum(-1)
        return torch.cat([ex, ey], dim=1)


def mlp(sizes: list[int], final_act: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or final_act:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class ConvTrunk(nn.Module):
    def __init__(self, channels: tuple[int, ...]):
        super().__init__()
        layers, c_in = [], 3
        for i, c in enumerate(channels):
            layers += [nn.Conv2d(c_in, c, kernel_size=5 if i == 0 else 3, stride=2 if i < 2 else 1), nn.ReLU()]
            c_in = c
        self.conv = nn.Sequential(*layers[:-1])  # no ReLU before the soft-argmax
        self.keypoints = SpatialSoftmax()
        self.out_dim = 2 * channels[-1]

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return self.keypoints(self.conv(img))


class BCPolicy(nn.Module):
    def __init__(self, config: PolicyConfig, obs_dims: dict[str, int], stats: dict[str, tuple[np.ndarray, np.ndarray]]):
        super().__init__()
        self.config = config
        self.obs_dims = dict(obs_dims)
        low_dim = sum(obs_dims[k] for k in config.obs_keys)
        overlap = sorted(set(config.aux_keys) & set(config.obs_keys))
        if overlap:
            raise FgbenchError(f"aux_keys {overlap} are also policy inputs; an auxiliary target must be "
                               "state the policy does not observe")
        for key in (*config.obs_keys, *config.aux_keys):
            mean, std = stats[key]
            self.register_buffer(f"mean_{key}", torch.as_tensor(mean, dtype=torch.float32))
            self.register_buffer(f"std_{key}", torch.as_tensor(std, dtype=torch.float32))
        self.trunks = nn.ModuleDict({k: ConvTrunk(config.conv_channels) for k in config.image_keys})
        in_dim = low_dim + sum(t.out_dim for t in self.trunks.values())
        self.encoder = mlp([in_dim, *config.encoder_sizes, config.hidden_dim], final_act=True)
        self.decoder = mlp([config.hidden_dim, *config.decoder_sizes, config.action_chunk * config.action_dim],
                           final_act=False)
        aux_dim = sum(obs_dims[k] for k in config.aux_keys)
        self.aux_head = nn.Linear(in_dim, aux_dim) if config.aux_keys else None
        self.reset()

    def _standardise(self, obs: dict[str, torch.Tensor], key: str) -> torch.Tensor:
        return (obs[key].float() - getattr(self, f"mean_{key}")) / getattr(self, f"std_{key}")

    def _inputs(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The encoder MLP's input: standardised low-dim obs and each camera's keypoints."""
        parts = [self._standardise(obs, k) for k in self.config.obs_keys]
        for key, trunk in self.trunks.items():
            img = obs[key].float().permute(0, 3, 1, 2) / 255.0
            parts.append(trunk(img))
        return torch.cat(parts, dim=-1)

    # -- the split ---------------------------------------------------------------------------------
    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """obs: key -> (B, ...) float tensors (images (B, H, W, 3) uint8 or float in [0, 255])."""
        return self.encoder(self._inputs(obs))

    def decode(self, h: torch.Tensor) -> torch.Tensor:
        """h (..., K) -> the action (..., A) this step predicts for itself (see `executed` for chunks)."""
        return self._chunk(h)[..., 0, :]

    def _chunk(self, h: torch.Tensor) -> torch.Tensor:
        """The deterministic head's predictions for this step and the next k - 1: (..., k, A)."""
        return torch.tanh(self.decoder(h)).unflatten(-1, (self.config.action_chunk, self.config.action_dim))

    def executed(self, h: torch.Tensor) -> torch.Tensor:
        """One episode's h (T, K), from its first step -> the actions (T, A) the policy executes:
        decode(h), or with chunks the temporal ensemble of the predictions made for each step."""
        if self.config.action_chunk == 1:
            return self.decode(h)
        return self._ensemble(self._chunk(h))

    def _ensemble(self, chunks: torch.Tensor) -> torch.Tensor:
        """Consecutive steps' chunks (T, k, A), from an episode's first step -> each step's action (T, A)."""
        total, weight = torch.zeros_like(chunks[:, 0]), torch.zeros(len(chunks), 1)
        for age in range(min(self.config.action_chunk, len(chunks))):  # chunks[t - age] predicted step t
            w = float(np.exp(self.config.chunk_decay * age))
            total[age:] += w * chunks[:len(chunks) - age, age]
            weight[age:] += w
        return total / weight

    def forward(self, obs):
        return self.decode(self.encode(obs))

    def _action_losses(self, h: torch.Tensor, actions: torch.Tensor) -> dict:
        """Means over the batch. `action`: the MSE of decode(h), comparable between configs; with
        chunks (actions then (..., k, A)) also `chunk`, the MSE over the whole chunk, which is
        what they train on."""
        if self.config.action_chunk == 1:
            return {"action": F.mse_loss(self.decode(h), actions)}
        chunk = self._chunk(h)
        return {"action": F.mse_loss(chunk[..., 0, :], actions[..., 0, :]), "chunk": F.mse_loss(chunk, actions)}

    def losses(self, obs: dict[str, torch.Tensor], actions: torch.Tensor) -> dict:
        """Training losses: the action losses (`_action_losses`) and, with aux_keys, `aux` (MSE of
        the standardised privileged state predicted by the auxiliary head; obs must then hold the
        aux keys)."""
        inputs = self._inputs(obs)
        out = self._action_losses(self.encoder(inputs), actions)
        if self.aux_head is not None:
            out["aux"] = self._aux_loss(obs, inputs)
        return out

    def _aux_loss(self, obs, inputs):
        target = torch.cat([self._standardise(obs, k) for k in self.config.aux_keys], dim=-1)
        return F.mse_loss(self.aux_head(inputs), target)

    def reset(self) -> None:
        """A new episode starts (the MLP keeps no state but, with chunks, the last k steps' chunks)."""
        self._recent_chunks: list[torch.Tensor] = []

    @property
    def last_chunk(self) -> np.ndarray | None:
        """The chunk (k, A) the last `act` predicted, before the ensemble; None without chunks
        (or before the first step). Rollouts record it for detectors that compare chunks (STAC)."""
        return self._recent_chunks[-1].numpy() if self._recent_chunks else None

    def _act_from(self, h: torch.Tensor) -> np.ndarray:
        """The action to execute after this step's h (K,): `executed` over the steps so far."""
        if self.config.action_chunk == 1:
            return self.decode(h).numpy().astype(np.float64)
        self._recent_chunks = [*self._recent_chunks[-(self.config.action_chunk - 1):], self._chunk(h)]
        return self._ensemble(torch.stack(self._recent_chunks))[-1].numpy().astype(np.float64)

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """One step: numpy obs -> (action, h)."""
        batch = {k: torch.as_tensor(np.asarray(obs[k]))[None] for k in (*self.config.obs_keys, *self.config.image_keys)}
        h = self.encode(batch)[0]
        return self._act_from(h), h.numpy()

    @torch.no_grad()
    def episode_features(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(h, a) of every step of one episode, obs: key -> (T, ...): what `act` gives step by
        step from `reset` (up to float summation order), in one batched pass."""
        h = self.encode(obs)
        return h, self.executed(h)

    @property
    def feature_dim(self) -> int:
        return self.config.hidden_dim + self.config.action_dim

    # -- checkpoint --------------------------------------------------------------------------------
    def save(self, path: Path, extra: dict | None = None) -> Path:
        payload = {
            "format": "fgbench-policy-1",
            "config": asdict(self.config),
            "obs_dims": self.obs_dims,
            "state_dict": self.state_dict(),
            "extra": extra or {},
        }
        # through memory: torch.save names the archive's root folder after the file, and the
        # temporary file's random name would make the same checkpoint different bytes each time
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        with atomic_path(path) as tmp:
            tmp.write_bytes(buffer.getvalue())
        return Path(path)


class BCRNNPolicy(BCPolicy):
    """robomimic's BC-RNN (module docstring): the inputs, through the optional `encoder_sizes` MLP,
    into an LSTM whose top-layer output is h."""

    def __init__(self, config: PolicyConfig, obs_dims: dict[str, int], stats: dict[str, tuple[np.ndarray, np.ndarray]]):
        super().__init__(config, obs_dims, stats)
        in_dim = self.encoder[0].in_features
        self.encoder = mlp([in_dim, *config.encoder_sizes], final_act=True)  # empty sizes: the identity
        rnn_in = config.encoder_sizes[-1] if config.encoder_sizes else in_dim
        self.rnn = nn.LSTM(rnn_in, config.hidden_dim, num_layers=config.rnn_layers, batch_first=True)
        self.reset()

    def _sequence_inputs(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """obs: key -> (B, T, ...) -> the inputs (B, T, D), each step through the same trunks."""
        b, t = next(iter(obs.values())).shape[:2]
        flat = {k: v.reshape(b * t, *v.shape[2:]) for k, v in obs.items()}
        return self._inputs(flat).view(b, t, -1)

    def encode_sequence(self, obs: dict[str, torch.Tensor], state=None) -> tuple[torch.Tensor, tuple]:
        """obs: key -> (B, T, ...) -> (h (B, T, K), the LSTM state after the last step);
        state None: a zero state, as at an episode start."""
        h, state = self.rnn(self.encoder(self._sequence_inputs(obs)), state)
        return h, state

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """One step from a zero state, per batch row (B, ...) -> (B, K): what h is at an episode's first step."""
        return self.encode_sequence({k: v[:, None] for k, v in obs.items()})[0][:, 0]

    def losses(self, obs: dict[str, torch.Tensor], actions: torch.Tensor) -> dict:
        """Training losses on windows: obs key -> (B, T, ...), actions (B, T, [k,] A), each window from a zero state."""
        inputs = self._sequence_inputs(obs)
        h, _ = self.rnn(self.encoder(inputs))
        out = self._action_losses(h, actions)
        if self.aux_head is not None:
            out["aux"] = self._aux_loss(obs, inputs)
        return out

    def reset(self) -> None:
        super().reset()
        self._state, self._steps = None, 0

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """One step: numpy obs -> (action, h); the state starts from zero every seq_len steps."""
        if self._steps % self.config.seq_len == 0:
            self._state = None
        batch = {k: torch.as_tensor(np.asarray(obs[k]))[None, None] for k in (*self.config.obs_keys, *self.config.image_keys)}
        h, self._state = self.encode_sequence(batch, self._state)
        self._steps += 1
        h = h[0, 0]
        return self._act_from(h), h.numpy()

    @torch.no_grad()
    def episode_features(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        length = next(iter(obs.values())).shape[0]
        h = self.encode_sequence(_episode_windows(obs, self.config.seq_len))[0].reshape(-1, self.config.hidden_dim)
        h = h[:length]
        return h, self.executed(h)


POLICY_CLASSES = {"bc": BCPolicy, "bc_rnn": BCRNNPolicy}


def _episode_windows(arrays: dict, length: int) -> dict:
    """One episode's arrays (T, ...) cut into consecutive windows (ceil(T / length), length, ...),
    the last padded by repeating the final step (robomimic pads its training windows this way)."""
    t = next(iter(arrays.values())).shape[0]
    n = -(-t // length)
    idx = torch.clamp(torch.arange(n * length), max=t - 1)
    return {k: torch.as_tensor(v)[idx].reshape(n, length, *v.shape[1:]) for k, v in arrays.items()}


def load_policy(path: str | Path) -> BCPolicy:
    path = Path(path)
    if not path.is_file():
        raise FgbenchError(f"policy checkpoint {path} does not exist; train one with `fgbench train-policy`")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise FgbenchError(f"{path} is not a readable fgbench policy checkpoint ({exc}); retrain it") from None
    if not isinstance(payload, dict) or payload.get("format") != "fgbench-policy-1":
        raise FgbenchError(f"{path} is not an fgbench policy checkpoint (format {payload.get('format')!r})")
    cfg = payload["config"]
    config = PolicyConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    dims = payload["obs_dims"]
    dummy = {k: (np.zeros(dims[k]), np.ones(dims[k])) for k in (*config.obs_keys, *config.aux_keys)}
    policy = POLICY_CLASSES[config.policy_class](config, dims, dummy)
    policy.load_state_dict(payload["state_dict"])
    policy.eval()
    policy.extra = payload["extra"]
    return policy


# -- training ---------------------------------------------------------------------------------------
def _stack(episodes: list[Episode], key: str) -> np.ndarray:
    return np.concatenate([ep.obs[key] for ep in episodes])


def _random_shift(img: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """DrQ-style augmentation: pad by replication and crop back at a random offset per sample."""
    n, h, w, c = img.shape
    padded = F.pad(img.permute(0, 3, 1, 2).float(), (pad, pad, pad, pad), mode="replicate")
    ox = torch.randint(0, 2 * pad + 1, (n,), generator=gen)
    oy = torch.randint(0, 2 * pad + 1, (n,), generator=gen)
    rows = (oy[:, None] + torch.arange(h)[None])[:, :, None].expand(n, h, w)
    cols = (ox[:, None] + torch.arange(w)[None])[:, None, :].expand(n, h, w)
    out = padded[torch.arange(n)[:, None, None], :, rows, cols]  # (n, h, w, c)
    return out


@dataclass
class TrainResult:
    policy: BCPolicy
    train_loss: float
    valid_loss: float
    seconds: float
    history: list = field(default_factory=list)
    # step -> {state_dict, valid_loss}: the weights checkpoint selection compares
    candidates: dict = field(default_factory=dict)
    threads: int = 1  # torch's intra-op threads during training


def train_policy(config: PolicyConfig, train: list[Episode], valid: list[Episode], log=None) -> TrainResult:
    if not config.image_keys:
        return _train(config, train, valid, log)
    # An image policy's backward pass fills with denormal floats as the keypoints sharpen, which
    # slows a CPU training step several times over (docs/experiments.md). Flushing them to zero
    # changes no result that matters and is what GPUs do by default. (Low-dim policies do not slow
    # down; their training is left exactly as their cached checkpoints were made.)
    torch.set_flush_denormal(True)
    try:
        return _train(config, train, valid, log)
    finally:
        torch.set_flush_denormal(False)


def _train(config: PolicyConfig, train: list[Episode], valid: list[Episode], log=None) -> TrainResult:
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    missing = sorted(set(config.aux_keys) - set(train[0].obs))
    if missing:
        raise FgbenchError(f"the training episodes lack the auxiliary target(s) {missing}; load them with "
                           "the demos (fgbench.pipeline.ensure_policy fills them in from the demos' states)")
    obs_dims = {k: int(train[0].obs[k].shape[-1]) for k in (*config.obs_keys, *config.aux_keys)}
    stats = {}
    for k in obs_dims:
        x = _stack(train, k).astype(np.float64)
        stats[k] = (x.mean(0), np.maximum(x.std(0), 1e-3))
    policy = POLICY_CLASSES[config.policy_class](config, obs_dims, stats)

    keys = (*config.obs_keys, *config.image_keys, *config.aux_keys)
    data = {k: torch.as_tensor(_stack(train, k)) for k in keys}
    actions = torch.as_tensor(np.concatenate([ep.actions for ep in train]), dtype=torch.float32)
    windows = config.policy_class == "bc_rnn"
    # the last index of each step's episode: windows and chunks that run past it are padded with it
    lengths = [len(ep.actions) for ep in train]
    episode_end = torch.as_tensor(np.repeat(np.cumsum(lengths) - 1, lengths))
    offsets, chunk_offsets = torch.arange(config.seq_len), torch.arange(config.action_chunk)
    vdata, vactions = _validation_split(valid, keys, config) if valid else (None, None)
    opt = torch.optim.Adam(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.steps) \
        if config.lr_schedule == "cosine" else None
    candidates = {}
    n = len(actions)
    start = time.perf_counter()
    history = []
    running = 0.0
    for step in range(1, config.steps + 1):
        idx = torch.randint(0, n, (min(config.batch_size, n),), generator=gen)
        if windows:  # (B, seq_len): windows starting at the sampled steps
            idx = torch.minimum(idx[:, None] + offsets, episode_end[idx][:, None])
        batch = {k: data[k][idx] for k in keys}
        targets = actions[idx] if config.action_chunk == 1 else \
            actions[torch.minimum(idx[..., None] + chunk_offsets, episode_end[idx][..., None])]
        if config.shift_augment:
            for k in config.image_keys:
                frames = batch[k].flatten(0, idx.dim() - 1)  # every frame shifted on its own
                batch[k] = _random_shift(frames, config.shift_augment, gen).view(batch[k].shape)
        losses = policy.losses(batch, targets)
        loss = losses["chunk"] if config.action_chunk > 1 else losses["action"]
        if "aux" in losses:
            loss = loss + config.aux_weight * losses["aux"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if schedule:
            schedule.step()
        if len(config.candidate_steps) > 1 and step in config.candidate_steps:
            vloss = _eval_losses(policy, vdata, vactions)["action"] if vdata else float("nan")
            candidates[step] = {"state_dict": copy.deepcopy(policy.state_dict()), "valid_loss": vloss}
        # `running` tracks the action loss (comparable across configs), not the weighted total
        running = 0.98 * running + 0.02 * losses["action"].item() if step > 1 else losses["action"].item()
        if step % max(1, config.steps // 10) == 0 or step == config.steps:
            vlosses = _eval_losses(policy, vdata, vactions) if vdata else {"action": float("nan")}
            entry = {"step": step, "train_loss": running, "valid_loss": vlosses["action"]}
            if "aux" in vlosses:
                entry["valid_aux_loss"] = vlosses["aux"]  # standardised MSE: 1 - R^2 of the privileged state
            history.append(entry)
            if log:
                log(f"step {step}/{config.steps}  train {running:.4f}  valid {vlosses['action']:.4f}"
                    + (f"  valid aux {vlosses['aux']:.3f}" if "aux" in vlosses else ""))
    policy.eval()
    seconds = time.perf_counter() - start
    return TrainResult(policy, running, history[-1]["valid_loss"], seconds, history, candidates,
                       torch.get_num_threads())


def _validation_split(valid: list[Episode], keys: tuple[str, ...], config: PolicyConfig):
    """The validation episodes as the policy meets them: every step (bc), or each episode cut into
    the consecutive windows a rollout resets between (bc_rnn; the last one padded)."""
    actions = [_chunk_targets(torch.as_tensor(ep.actions, dtype=torch.float32), config.action_chunk) for ep in valid]
    if config.policy_class == "bc":
        return {k: torch.as_tensor(_stack(valid, k)) for k in keys}, torch.cat(actions)
    cut = [_episode_windows({**{k: ep.obs[k] for k in keys}, "_actions": a}, config.seq_len)
           for ep, a in zip(valid, actions)]
    data = {k: torch.cat([c[k] for c in cut]) for k in keys}
    return data, torch.cat([c["_actions"] for c in cut])


def _chunk_targets(actions: torch.Tensor, k: int) -> torch.Tensor:
    """One episode's actions (T, A) -> each step's next k (T, k, A), the last repeated past the
    end; k = 1: the actions themselves."""
    if k == 1:
        return actions
    idx = torch.clamp(torch.arange(len(actions))[:, None] + torch.arange(k), max=len(actions) - 1)
    return actions[idx]


@torch.no_grad()
def _eval_losses(policy: BCPolicy, data, actions, batch: int = 1024) -> dict[str, float]:
    """Mean losses over a whole split (validation): each batch's means, weighted by its size
    (every sample, a step or a window, has the same number of elements); `batch` counts steps."""
    policy.eval()
    totals: dict[str, float] = {}
    batch = max(1, batch // (actions.shape[1] if policy.config.policy_class == "bc_rnn" else 1))
    for i in range(0, len(actions), batch):
        part = actions[i:i + batch]
        losses = policy.losses({k: v[i:i + batch] for k, v in data.items()}, part)
        for name, value in losses.items():
            totals[name] = totals.get(name, 0.0) + value.item() * len(part)
    policy.train()
    return {name: total / len(actions) for name, total in totals.items()}
