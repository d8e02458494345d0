"""AnomalyCLIP (Zhou et al., ICLR 2024, "AnomalyCLIP: Object-agnostic Prompt Learning for Zero-shot
Anomaly Detection") as an image-level, single-frame failure detector.

Method. CLIP stays frozen. Two text prompts with learnable context vectors, shared by every kind
of object ("object-agnostic"),

    g_n = "[V1] ... [Vn] object."            g_a = "[W1] ... [Wn] damaged object."

are encoded by CLIP's text encoder; in addition, learnable tokens replace the first tokens of the
sequence inside the first layers of the text transformer (the paper's "text prompt tuning": depth
9, 4 tokens). The image-level anomaly score of an image x with CLIP image embedding f(x) is the
probability of the abnormal prompt,

    s(x) = exp(cos(f, g_a)/T) / (exp(cos(f, g_n)/T) + exp(cos(f, g_a)/T)),

T = 0.07 as in the reference code (`temperature`; `temperature=None` uses CLIP's own logit scale,
1/100 for OpenAI CLIP). With two prompts s is a monotone function of cos(f, g_a) - cos(f, g_n), so
T changes no ranking metric at test time; it matters only for learning. The prompts are learned
on an *auxiliary* labelled anomaly data set (the paper: on MVTec AD to test on everything else, on
VisA to test on MVTec AD) and then used zero-shot on unseen objects and domains.

What is implemented here
  - the object-agnostic learnable context vectors (n = 12, N(0, 0.02) initialisation) and the
    learnable tokens in the text encoder's layers (`text_deep_depth`, `text_deep_length`;
    depth <= 1 turns them off);
  - the image-level score above, from the global image embedding;
  - `learn_prompts(images, labels)`: the image-level cross-entropy term of the paper's loss, with
    CLIP frozen (Adam, lr 1e-3, betas (0.5, 0.999), batch 8, 15 epochs as in the reference code),
    on any labelled image set; `save_prompts` / `load_prompts` and `prompts_path`;
    `learn_prompts_from_mvtec(root)` reads the MVTec AD layout for the paper's training set.
What is omitted, and why
  - DPAM (diagonally prominent attention: V-V self-attention in the last 20 image-encoder layers)
    and the multi-layer patch-level anomaly maps with their focal + dice losses. They exist for
    pixel-level segmentation, need ground-truth masks to train, and the reference code takes the
    image-level score from the global embedding without them. A frame-level failure detector only
    uses the image-level score. Consequence: prompts learned here get the global CE term only, not
    the local terms that the paper also back-propagates into them.
  - the 518 px input of the reference code (interpolated position embedding). Benchmark frames are
    84 x 84, so a larger input adds no detail; `image_size` (None = the model's native 336) sets it.

On the benchmark the detector is zero-shot: `fit()` loads CLIP and the learned prompts and does not
look at the benchmark rollouts, not even for normalisation (AUROC, AUPRC and the split-conformal
threshold are all invariant to a monotone rescaling of the score, so normalising would change no
reported number). Frames are the task's detector camera (84 x 84 uint8), resized to CLIP's input
size with CLIP's own transform (bicubic, shortest side, centre crop) and normalisation. Cost:
ViT-L-14-336 took 8-13 s per frame on this repository's shared 2-core CPU machine (measured with
random weights), so benchmark-scale runs need a GPU or a `stride`.

Auxiliary set and weights. No anomaly data set (MVTec AD, VisA) and no pretrained CLIP weights are
on this machine, so the default configuration reports `not_run` until both exist:
  (a) CLIP ViT-L-14-336 with OpenAI weights (open_clip tag "openai", the paper's backbone), found in
      open_clip's cache under <weights_dir>/open_clip; get it on a machine with internet with
          python -c "import open_clip; open_clip.create_model_and_transforms('ViT-L-14-336',
              pretrained='openai', cache_dir='<weights_dir>/open_clip')"
      (or point `clip_checkpoint` at a local open_clip checkpoint file);
  (b) learned prompts at `prompts_path` (default <weights_dir>/anomalyclip/prompts-ViT-L-14-336-openai.pt):
      learn them once on MVTec AD (the paper's choice for testing on other domains) with
          from fgbench.baselines.anomalyclip import learn_prompts_from_mvtec
          learn_prompts_from_mvtec("/data/mvtec_anomaly_detection")
      (1,725 test images through ViT-L-14-336: a GPU job, minutes there, hours on a CPU).
<weights_dir> is the config's `weights_dir`, else $FGBENCH_WEIGHTS, else ~/.cache/fgbench/weights.

Without learned prompts the detector does not silently fall back: `prompts="handcrafted"` is an
explicit option that uses the plain prompts "object." / "damaged object." (no learned context). It
is the ablation the learned prompts replace, not AnomalyCLIP, and is labelled so in `describe()`.
`clip_model="tiny"` builds a small random CLIP for tests: no weights, and not a result.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fgbench.baselines import _vision as V
from fgbench.data import Frame, Rollout
from fgbench.detector import Detector, register_detector
from fgbench.errors import FgbenchError

PROMPT_MODES = ("learned", "handcrafted")
PROMPTS_FORMAT = "fgbench.anomalyclip.prompts/1"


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


# -- text side ------------------------------------------------------------------------------------
class _TextTower:
    """The pieces of an open_clip text encoder the prompt learner needs (CLIP keeps them at the top
    level, CustomTextCLIP under .text)."""

    def __init__(self, clip):
        import open_clip

        owner = clip if isinstance(clip, open_clip.CLIP) else getattr(clip, "text", None)
        needed = ("token_embedding", "positional_embedding", "transformer", "ln_final", "text_projection")
        if owner is None or not all(hasattr(owner, k) for k in needed):
            raise FgbenchError(f"anomalyclip needs an open_clip model with CLIP's own text transformer; "
                               f"{type(clip).__name__} has a different text tower (e.g. a Hugging Face one)")
        pool = getattr(owner, "text_pool_type", getattr(owner, "pool_type", "argmax"))
        if pool != "argmax" or getattr(owner, "cls_emb", None) is not None:
            raise FgbenchError(f"anomalyclip needs a text encoder pooled at the end-of-text token (argmax); "
                               f"got {pool!r}")
        self.owner = owner
        self.token_embedding = owner.token_embedding
        self.positional_embedding = owner.positional_embedding
        self.blocks = owner.transformer.resblocks
        self.ln_final = owner.ln_final
        self.text_projection = owner.text_projection
        self.context_length = int(owner.positional_embedding.shape[0])
        self.width = int(owner.token_embedding.weight.shape[1])

    @property
    def attn_mask(self):
        return getattr(self.owner, "attn_mask", None)

    def encode_embeddings(self, x: torch.Tensor, tokens: torch.Tensor,
                          deep: torch.Tensor | None = None) -> torch.Tensor:
        """Text features of token embeddings x (B, L, width); `deep` (layers-1, k, width) replaces
        positions 1..k before each of the blocks 1..len(deep) (the learnable tokens in the encoder)."""
        x = x + self.positional_embedding.to(x.dtype)
        mask = self.attn_mask
        for i, block in enumerate(self.blocks):
            if deep is not None and 1 <= i <= len(deep):
                k = deep.shape[1]
                x = torch.cat([x[:, :1], deep[i - 1].unsqueeze(0).expand(len(x), -1, -1), x[:, 1 + k:]], dim=1)
            x = block(x, attn_mask=mask)
        x = self.ln_final(x)
        x = x[torch.arange(len(x), device=x.device), tokens.argmax(dim=-1)]
        if isinstance(self.text_projection, nn.Linear):
            return self.text_projection(x)
        return x @ self.text_projection if self.text_projection is not None else x


def _prompt_tokens(tokenizer, texts: list[str], tower: _TextTower) -> torch.Tensor:
    tokens = tokenizer(texts)
    if tokens.shape[1] != tower.context_length or int((tokens != 0).sum(dim=-1).max()) >= tower.context_length:
        # the tokenizer truncates silently; a prompt that needs the whole context may have been cut
        raise FgbenchError(f"anomalyclip prompts {texts} do not fit CLIP's {tower.context_length}-token context; "
                           "use fewer context tokens (n_ctx) or a shorter object_name")
    return tokens


class ObjectAgnosticPrompts(nn.Module):
    """The two learnable prompts "[V1..Vn] object." (normal, row 0) and "[W1..Wn] damaged object."
    (abnormal, row 1), plus learnable tokens inside the text encoder shared by both."""

    def __init__(self, tower: _TextTower, tokenizer, object_name: str, n_ctx: int, deep_depth: int,
                 deep_length: int, seed: int = 0):
        super().__init__()
        self.object_name, self.n_ctx = object_name, n_ctx
        placeholder = " ".join(["X"] * n_ctx)
        tokens = _prompt_tokens(tokenizer, [f"{placeholder} {object_name}.", f"{placeholder} damaged {object_name}."],
                                tower)
        device = tower.token_embedding.weight.device
        tokens = tokens.to(device)
        with torch.no_grad():
            embedded = tower.token_embedding(tokens)
        self.register_buffer("tokens", tokens, persistent=False)
        self.register_buffer("prefix", embedded[:, :1].clone(), persistent=False)  # start-of-text
        self.register_buffer("suffix", embedded[:, 1 + n_ctx:].clone(), persistent=False)  # class words, ".", eot, pad
        gen = torch.Generator().manual_seed(seed)
        n_deep = max(0, min(deep_depth, len(tower.blocks)) - 1)
        self.ctx = nn.Parameter(torch.randn(2, n_ctx, tower.width, generator=gen).mul_(0.02).to(device))
        self.deep = nn.Parameter(torch.randn(n_deep, deep_length, tower.width, generator=gen).mul_(0.02).to(device))

    def forward(self, tower: _TextTower) -> torch.Tensor:
        """(2, D) unit-norm text features: row 0 normal, row 1 abnormal."""
        x = torch.cat([self.prefix, self.ctx.to(self.prefix.dtype), self.suffix], dim=1)
        deep = self.deep if len(self.deep) else None
        return F.normalize(tower.encode_embeddings(x, self.tokens, deep), dim=-1)

    def meta(self) -> dict:
        return {"object_name": self.object_name, "n_ctx": self.n_ctx,
                "deep_depth": len(self.deep) + 1 if len(self.deep) else 0, "deep_length": int(self.deep.shape[1])}


# -- the detector ---------------------------------------------------------------------------------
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


# -- the paper's auxiliary training set -----------------------------------------------------------
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def labelled_images_from_mvtec(root: str | Path, size: int, categories: Sequence[str] | None = None):
    """MVTec AD's test split as (images (N, size, size, 3) uint8, labels (N,)): every
    <root>/<category>/test/<type>/*.png, label 0 for type "good", 1 otherwise (AnomalyCLIP learns its
    prompts on this split). Images are resized to size x size (bicubic) while loading."""
    from PIL import Image

    root = Path(root).expanduser()
    cats = sorted(p.name for p in root.iterdir() if (p / "test").is_dir()) if root.is_dir() else []
    if categories is not None:
        cats = [c for c in cats if c in set(categories)]
    if not cats:
        raise FgbenchError(f"no MVTec AD categories under {root} (expected <root>/<category>/test/<type>/*.png)")
    images, labels = [], []
    for cat in cats:
        for kind in sorted(p for p in (root / cat / "test").iterdir() if p.is_dir()):
            for file in sorted(f for f in kind.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES):
                with Image.open(file) as im:
                    images.append(np.asarray(im.convert("RGB").resize((size, size), Image.BICUBIC), dtype=np.uint8))
                labels.append(0 if kind.name == "good" else 1)
    return np.stack(images), np.array(labels, dtype=np.int64)


def learn_prompts_from_mvtec(root: str | Path, out: str | Path | None = None, *, epochs: int = 15, lr: float = 1e-3,
                             batch_size: int = 8, seed: int = 0, **config) -> Path:
    """Learn AnomalyCLIP prompts on MVTec AD's test split (the paper's auxiliary set for testing on
    other domains) and save them to `out` (default: the config's prompts path). Needs the CLIP weights."""
    det = AnomalyCLIP(seed=seed, **config)
    det._ensure_model()
    size = V.clip_image_size(det.clip)[0]
    images, labels = labelled_images_from_mvtec(root, size)
    det.learn_prompts(images, labels, epochs=epochs, lr=lr, batch_size=batch_size,
                      trained_on=f"MVTec AD test split ({root})")
    return det.save_prompts(out)


__all__ = ["AnomalyCLIP", "AnomalyCLIPConfig", "ObjectAgnosticPrompts", "labelled_images_from_mvtec",
           "learn_prompts_from_mvtec"]
