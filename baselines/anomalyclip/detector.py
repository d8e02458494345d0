"""AnomalyCLIP the detector: its config, CLIP and the prompts (learned, saved, loaded or handcrafted),
and the image-level score per frame. The method is described in the package docstring."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from fgbench.baselines import _vision as V
from fgbench.baselines.anomalyclip.prompts import PROMPTS_FORMAT, ObjectAgnosticPrompts, _prompt_tokens, _TextTower
from fgbench.data import Frame, Rollout
from fgbench.detector import Detector, register_detector
from fgbench.errors import FgbenchError

PROMPT_MODES = ("learned", "handcrafted")


@dataclass(frozen=True)
class AnomalyCLIPConfig:
    weights_dir: str | None = None  # None: $FGBENCH_WEIGHTS, else ~/.cache/fgbench/weights
    clip_model: str = "ViT-L-14-336"  # the paper's backbone; "tiny" = random test model
    clip_pretrained: str = "openai"
    clip_checkpoint: str | None = None  # a local open_clip checkpoint file instead of the tag's cache
    image_size: int | None = None  # None: the model's native size (336); the reference code uses 518
    prompts: str = "learned"  # "learned" (AnomalyCLIP) or "handcrafted" (the explicit no-learning ablation)
    prompts_path: str | None = None  # None: <weights_dir>/anomalyclip/prompts-<clip_model>-<clip_pretrained>.pt
    object_name: str = "object"
    n_ctx: int = 12  # learnable context tokens per prompt (paper: 12)
    text_deep_depth: int = 9  # layers 1..depth-1 of the text encoder get learnable tokens (paper: 9)
    text_deep_length: int = 4  # learnable tokens per such layer (paper: 4)
    temperature: float | None = 0.07  # reference code; None = CLIP's logit scale
    batch_size: int = 16  # frames per image-encoder batch in score()
    stride: int = 1  # score every k-th frame, hold the score in between (streaming does the same)
    device: str = "auto"

    @classmethod
    def from_config(cls, config: dict) -> "AnomalyCLIPConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise FgbenchError(f"anomalyclip got unknown config keys {unknown}; known keys: {sorted(known)}")
        cfg = cls(**config)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.prompts not in PROMPT_MODES:
            raise FgbenchError(f"anomalyclip prompts {self.prompts!r} unknown; choose from {PROMPT_MODES}")
        if self.n_ctx < 1 or self.text_deep_length < 1 or self.text_deep_depth < 0:
            raise FgbenchError("anomalyclip needs n_ctx >= 1, text_deep_length >= 1 and text_deep_depth >= 0")
        if self.text_deep_depth > 1 and self.text_deep_length > self.n_ctx:
            raise FgbenchError(f"anomalyclip text_deep_length ({self.text_deep_length}) replaces context tokens and "
                               f"cannot exceed n_ctx ({self.n_ctx})")
        if self.temperature is not None and not self.temperature > 0:
            raise FgbenchError(f"anomalyclip temperature must be > 0 (or None for CLIP's logit scale), "
                               f"got {self.temperature}")
        if self.batch_size < 1:
            raise FgbenchError(f"anomalyclip batch_size must be >= 1, got {self.batch_size}")
        V.check_stride("anomalyclip", self.stride)

    @property
    def root(self) -> Path:
        return V.weights_root(self.weights_dir)

    @property
    def default_prompts_path(self) -> Path:
        tag = "tiny" if self.clip_model == V.TINY else f"{self.clip_model}-{self.clip_pretrained}"
        return self.root / "anomalyclip" / f"prompts-{tag.replace('/', '-')}.pt"

    @property
    def resolved_prompts_path(self) -> Path:
        return Path(self.prompts_path).expanduser() if self.prompts_path else self.default_prompts_path


@register_detector("anomalyclip")
class AnomalyCLIP(Detector):
    """AnomalyCLIP's image-level score per frame; zero-shot on the benchmark (see the module docstring)."""

    consumes = "images"
    needs_pretrained_weights = True
    NOTE = ("anomalyclip: AnomalyCLIP's learnable object-agnostic text prompts (context vectors + text-encoder "
            "tokens) on frozen CLIP, image-level score only; DPAM and the pixel-level maps/losses are omitted. "
            "Zero-shot: prompts come from an auxiliary labelled set (MVTec AD), never from benchmark rollouts.")

    def __init__(self, seed: int = 0, **config):
        super().__init__(seed=seed, **config)
        self.cfg = AnomalyCLIPConfig.from_config(config)
        self.device = V.resolve_device(self.cfg.device)
        self.clip = None
        self.tokenizer = None
        self.tower: _TextTower | None = None
        self.learner: ObjectAgnosticPrompts | None = None
        self.prompts_source = ""
        self.prompt_history: dict = {}
        self.text_features: torch.Tensor | None = None
        self._t = 0
        self._held = float("nan")

    @property
    def is_tiny(self) -> bool:
        return self.cfg.clip_model == V.TINY

    # -- availability -------------------------------------------------------------------------------
    @classmethod
    def unavailable_reason(cls, **config) -> str | None:
        cfg = AnomalyCLIPConfig.from_config(config)
        reasons = []
        clip = V.clip_missing(cfg.clip_model, cfg.clip_pretrained, cfg.clip_checkpoint, cfg.root)
        if clip:
            reasons.append(clip)
        if cfg.prompts == "learned" and not cfg.resolved_prompts_path.is_file():
            reasons.append(
                f"learned prompts missing: {cfg.resolved_prompts_path} does not exist; learn them on an auxiliary "
                f"labelled anomaly set (the paper: MVTec AD) with `from fgbench.baselines.anomalyclip import "
                f"learn_prompts_from_mvtec; learn_prompts_from_mvtec('<mvtec_root>')` (or AnomalyCLIP.learn_prompts "
                f"and save_prompts) and set prompts_path, or run the explicit ablation prompts='handcrafted'")
        return "; ".join(reasons) or None

    # -- model ----------------------------------------------------------------------------------------
    def _ensure_model(self) -> None:
        if self.clip is not None:
            return
        c = self.cfg
        self.clip, self.tokenizer = V.build_clip(c.clip_model, c.clip_pretrained, c.clip_checkpoint, c.root,
                                                 self.device, image_size=c.image_size, seed=self.seed)
        self.tower = _TextTower(self.clip)

    def _temperature(self) -> float:
        if self.cfg.temperature is not None:
            return float(self.cfg.temperature)
        return 1.0 / float(self.clip.logit_scale.exp())

    def _new_learner(self, object_name: str | None = None, n_ctx: int | None = None, deep_depth: int | None = None,
                     deep_length: int | None = None) -> ObjectAgnosticPrompts:
        c = self.cfg
        return ObjectAgnosticPrompts(self.tower, self.tokenizer, object_name or c.object_name, n_ctx or c.n_ctx,
                                     c.text_deep_depth if deep_depth is None else deep_depth,
                                     deep_length or c.text_deep_length, seed=self.seed)

    @torch.no_grad()
    def _encode_images(self, images) -> torch.Tensor:
        """(N, D) unit-norm image embeddings, `batch_size` images per forward pass."""
        out = []
        for i in range(0, len(images), self.cfg.batch_size):
            x = V.clip_preprocess(images[i:i + self.cfg.batch_size], self.clip, self.device)
            out.append(F.normalize(self.clip.encode_image(x).float(), dim=-1))
        return torch.cat(out) if out else torch.zeros(0, 1)

    # -- prompts --------------------------------------------------------------------------------------
    def learn_prompts(self, images, labels, *, epochs: int = 15, lr: float = 1e-3, batch_size: int = 8,
                      save_to: str | Path | None = None, trained_on: str = "") -> dict:
        """Learn the prompts on a labelled image set (label 1 = anomalous), CLIP frozen, with the
        image-level cross-entropy of softmax(cos/T) against the labels. `images`: (N, H, W, 3)
        uint8 (or a list of such arrays). Returns {"loss_before", "loss_after", "epoch_losses"} (the
        losses over the whole set before and after learning, and each epoch's mean); `save_to`
        writes the prompts there (see save_prompts)."""
        labels = np.asarray(labels).astype(np.int64).reshape(-1)
        if len(labels) != len(images):
            raise FgbenchError(f"learn_prompts got {len(images)} images and {len(labels)} labels")
        if not set(np.unique(labels)) <= {0, 1} or len(np.unique(labels)) < 2:
            raise FgbenchError("learn_prompts needs labels 0 (normal) and 1 (anomalous), both present")
        if epochs < 1 or batch_size < 1 or not lr > 0:
            raise FgbenchError("learn_prompts needs epochs >= 1, batch_size >= 1 and lr > 0")
        self._ensure_model()
        feats = self._encode_images(images)
        y = torch.as_tensor(labels, device=feats.device)
        learner = self._new_learner()
        temperature = self._temperature()
        opt = torch.optim.Adam(learner.parameters(), lr=lr, betas=(0.5, 0.999))  # as the reference code
        gen = torch.Generator().manual_seed(self.seed)

        def full_loss() -> float:
            with torch.no_grad():
                return float(F.cross_entropy(feats @ learner(self.tower).T / temperature, y))

        history = {"loss_before": full_loss(), "epoch_losses": []}
        for _ in range(epochs):
            order = torch.randperm(len(y), generator=gen).to(feats.device)
            losses = []
            for i in range(0, len(y), batch_size):
                idx = order[i:i + batch_size]
                loss = F.cross_entropy(feats[idx] @ learner(self.tower).T / temperature, y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(loss.item())
            history["epoch_losses"].append(float(np.mean(losses)))
        history["loss_after"] = full_loss()
        history.update(n_images=int(len(y)), n_anomalous=int(labels.sum()), epochs=epochs, lr=lr, batch_size=batch_size,
                       temperature=temperature, trained_on=trained_on)
        learner.requires_grad_(False)
        self.learner, self.prompt_history = learner, history
        self.prompts_source = f"learned in memory on {trained_on or 'a labelled image set'}"
        self.text_features = None
        if save_to is not None:
            self.save_prompts(save_to)
        return history

    def save_prompts(self, path: str | Path | None = None) -> Path:
        """Write the learned prompts (context vectors and encoder tokens, with what they were learned
        for) to `path` (default: the config's prompts path)."""
        if self.learner is None:
            raise FgbenchError("anomalyclip has no learned prompts to save; call learn_prompts() or load_prompts() "
                               "first")
        path = Path(path).expanduser() if path is not None else self.cfg.resolved_prompts_path
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"format": PROMPTS_FORMAT, "clip_model": self.cfg.clip_model,
                    "clip_pretrained": self.cfg.clip_pretrained, "text_width": self.tower.width, **self.learner.meta(),
                    "ctx": self.learner.ctx.detach().cpu(), "deep": self.learner.deep.detach().cpu(),
                    "history": self.prompt_history}, path)
        return path

    def load_prompts(self, path: str | Path | None = None) -> None:
        """Read prompts written by save_prompts; they must be for this CLIP model."""
        path = Path(path).expanduser() if path is not None else self.cfg.resolved_prompts_path
        if not path.is_file():
            raise FgbenchError(f"anomalyclip prompts file {path} does not exist; learn prompts first (learn_prompts / "
                               "learn_prompts_from_mvtec) or use prompts='handcrafted'")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise FgbenchError(f"anomalyclip could not read prompts file {path} ({exc}); write it with "
                               "save_prompts") from exc
        if not isinstance(blob, dict) or blob.get("format") != PROMPTS_FORMAT:
            raise FgbenchError(f"{path} is not an anomalyclip prompts file (format {PROMPTS_FORMAT}); "
                               "write it with AnomalyCLIP.save_prompts")
        self._ensure_model()
        if (blob["clip_model"], blob["clip_pretrained"]) != (self.cfg.clip_model, self.cfg.clip_pretrained) \
                or blob["text_width"] != self.tower.width:
            raise FgbenchError(f"prompts in {path} were learned for CLIP {blob['clip_model']} "
                               f"{blob['clip_pretrained']!r}, this detector uses {self.cfg.clip_model} "
                               f"{self.cfg.clip_pretrained!r}; learn prompts for this model or configure the matching "
                               "clip_model/clip_pretrained")
        learner = self._new_learner(blob["object_name"], int(blob["n_ctx"]), int(blob["deep_depth"]),
                                    int(blob["deep_length"]))
        if learner.deep.shape != blob["deep"].shape:
            raise FgbenchError(f"prompts in {path} have encoder tokens of shape {tuple(blob['deep'].shape)}, this CLIP "
                               f"gives {tuple(learner.deep.shape)}; learn prompts for this model")
        with torch.no_grad():
            learner.ctx.copy_(blob["ctx"])
            learner.deep.copy_(blob["deep"])
        learner.requires_grad_(False)
        self.learner, self.prompt_history = learner, blob.get("history", {})
        self.prompts_source = str(path)
        self.text_features = None

    @torch.no_grad()
    def _prepare_text(self) -> None:
        self._ensure_model()
        if self.text_features is not None:
            return
        if self.cfg.prompts == "handcrafted":
            name = self.cfg.object_name
            tokens = _prompt_tokens(self.tokenizer, [f"{name}.", f"damaged {name}."], self.tower).to(self.device)
            embedded = self.tower.token_embedding(tokens)
            self.text_features = F.normalize(self.tower.encode_embeddings(embedded, tokens), dim=-1)
            self.prompts_source = f"handcrafted: '{name}.' / 'damaged {name}.' (ablation, not AnomalyCLIP)"
            return
        if self.learner is None:
            self.load_prompts()
        self.text_features = self.learner(self.tower).float()

    # -- Detector interface -----------------------------------------------------------------------
    def fit(self, train: Sequence[Rollout]) -> None:
        """Zero-shot: load CLIP and the prompts; the training rollouts are not used."""
        self._prepare_text()

    def reset(self) -> None:
        if self.text_features is None:
            raise FgbenchError("anomalyclip is not ready: call fit() before scoring")
        self._t, self._held = 0, float("nan")

    @torch.no_grad()
    def score_images(self, images) -> np.ndarray:
        """Anomaly probability of each image, (N,) float64."""
        self._prepare_text()
        feats = self._encode_images(images)
        logits = feats @ self.text_features.T / self._temperature()
        return logits.softmax(dim=-1)[:, 1].double().cpu().numpy()

    def step(self, frame: Frame) -> float:
        if self._t % self.cfg.stride == 0:
            self._held = float(self.score_images([V.frame_image(frame, "anomalyclip")])[0])
        self._t += 1
        return self._held

    def score(self, rollout: Rollout) -> np.ndarray:
        frames = V.rollout_frames(rollout, "anomalyclip")
        self.reset()
        scored = V.strided_indices(len(frames), self.cfg.stride)
        return V.hold(self.score_images(frames[scored]), len(frames), self.cfg.stride)

    def describe(self) -> dict:
        out = asdict(self.cfg)
        out.update(prompts_source=self.prompts_source, tiny_test_model=self.is_tiny,
                   temperature_used=self._temperature() if self.clip is not None else self.cfg.temperature)
        if self.prompt_history:
            out["prompt_history"] = {k: v for k, v in self.prompt_history.items() if k != "epoch_losses"}
        return out
