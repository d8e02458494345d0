"""SAA+ (Cao et al. 2023, "Segment Any Anomaly without Training via Hybrid Prompt
Regularization") as an image-level, single-frame failure detector.

Method (the original). Training-free: a text-prompted box detector (Grounding DINO) proposes
regions for anomaly descriptions (language prompts P^L: general ones such as "defect on <object>"
plus domain-expert ones), SAM turns each box into a mask, and hybrid prompts regularise the
proposals: property prompts P^P (a defect's box is smaller than a given fraction of the object,
boxes that are just "the object" are dropped, at most k masks), saliency prompts P^S (each region's
score is multiplied by exp(3 * its mean self-similarity saliency: image locations whose features
are dissimilar to the rest of the image score higher), and confidence prompts P^C (the box
detector's score; the top-k masks are fused into an anomaly map by a score-weighted average). The
image score is the maximum of the anomaly map.

What runs here, and what stands in for what
  - Grounding DINO has no package on this machine (and no weights), so region proposals come from
    SAM's automatic mask generator (a grid of point prompts, `SamAutomaticMaskGenerator`, with its
    predicted-IoU / stability / NMS filters), and each region's confidence is CLIP's (open_clip)
    text-region score instead of DINO's box-phrase score: the region's box (with a margin) is
    cropped from the frame, and its confidence is the largest softmax probability, over the
    anomaly descriptions and the plain-object prompt, of an anomaly description (CLIP's own logit
    scale as temperature). A region CLIP finds most similar to the plain-object prompt is dropped:
    the analogue of SAA+ discarding boxes whose phrase is the object itself. SAM therefore proposes
    class-agnostic regions first and the text prompts score them, where SAA+ proposes regions from
    text and then segments them; the hybrid prompt regularisation on top is SAA+'s.
  - Saliency: self-similarity as in SAA+'s single-instance strategy, s(p) = mean of the N largest
    values of (1 - cos(phi_p, phi_q)) / 2 over locations q (N = 400 of 64 x 64 in SAA+, here
    `saliency_top_fraction` of the grid), computed on SAM's image-encoder embedding (already
    computed for the masks) instead of SAA+'s ImageNet WideResNet-50 features (no such weights
    here, and one network fewer).
  - Property prompts: SAA+ bounds a defect box's area by a fraction of the detected object's box.
    A manipulation frame is a scene, not one object instance, so the object is the whole frame
    (SAA+'s single-instance case) and `max_region_area` / `min_region_area` are fractions of the
    frame, applied to region boxes as in the reference code. k_mask = 5 as in SAA+'s prompts.
  - Language prompts: SAA+'s general descriptions ("defect on {}", "damage on {}", "flaw on {}")
    with `object_name`, plus domain-expert prompts for manipulation failures written for this
    benchmark ("dropped {}", "{} knocked over", "{} fallen off the table"); the paper gives none.
  - SAA+ min-max normalises the maps over the whole test set before taking the max; that is a
    monotone rescaling, which changes no ranking metric, and needs the test set, so it is skipped.
  Not in SAA+'s reference code either: the IoU constraint of the paper.

Input: the task's detector camera frame (84 x 84 uint8) as is; SAM's predictor resizes it (longest
side to 1024) and normalises with SAM's pixel mean/std, CLIP crops use CLIP's own transform. The
anomaly map has the frame's size. Zero-shot: `fit()` loads the models and ignores the training
rollouts. `score(rollout)` runs the same per-frame computation as `step` (SAM's generator takes
one image at a time), so streaming and batch scores are identical; `stride=k` scores every k-th
frame and holds the score in between, in both.

Weights (none are on this machine, so the default configuration reports `not_run`):
  - SAM: the official checkpoint of `sam_model` at <weights_dir>/sam/ (or `sam_checkpoint`):
        vit_h  sam_vit_h_4b8939.pth  https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth  (2.4 GB)
        vit_l  sam_vit_l_0b3195.pth  https://dl.fbaipublicfiles.com/segment_anything/sam_vit_l_0b3195.pth  (1.2 GB)
        vit_b  sam_vit_b_01ec64.pth  https://dl.fbaipublicfiles.com/segment_anything/sam_vit_b_01ec64.pth  (375 MB)
    The default is vit_h, SAA+'s choice. This detector needs a GPU at benchmark scale: on a 2-core
    CPU even vit_b takes about two minutes per frame with the default 16 x 16 grid, most of it in
    the mask decoder, the price of grid-point proposals (SAA+ decodes only its few DINO boxes;
    docs/experiments.md). For a CPU run configure sam_model="vit_b", fewer points_per_side and a
    stride, and say so next to the numbers.
  - CLIP: ViT-L-14-336 'openai' in open_clip's cache under <weights_dir>/open_clip (the same file
    AnomalyCLIP uses); get it with
        python -c "import open_clip; open_clip.create_model_and_transforms('ViT-L-14-336',
            pretrained='openai', cache_dir='<weights_dir>/open_clip')"
<weights_dir> is the config's `weights_dir`, else $FGBENCH_WEIGHTS, else ~/.cache/fgbench/weights.
`sam_model="tiny"` / `clip_model="tiny"` build small random models for tests: no weights, not a result.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from fgbench.baselines import _vision as V
from fgbench.data import Frame, Rollout
from fgbench.detector import Detector, register_detector
from fgbench.errors import FgbenchError

GENERAL_PROMPTS = ("defect on {}", "damage on {}", "flaw on {}")  # SAA+'s general anomaly descriptions
MANIPULATION_PROMPTS = ("dropped {}", "{} knocked over", "{} fallen off the table")  # ours (domain expert)

NOTE = ("saa_plus: Grounding DINO is unavailable, so region proposals are SAM automatic masks (point grid) "
        "scored by CLIP (open_clip) similarity to the anomaly text prompts instead of DINO box scores; "
        "saliency uses SAM's image embedding instead of ImageNet WideResNet features; the object for the "
        "area prior is the whole frame.")


@dataclass(frozen=True)
class SAAPlusConfig:
    weights_dir: str | None = None  # None: $FGBENCH_WEIGHTS, else ~/.cache/fgbench/weights
    sam_model: str = "vit_h"  # SAA+'s; vit_l, vit_b, or "tiny" (random test model)
    sam_checkpoint: str | None = None  # None: <weights_dir>/sam/<official file name>
    clip_model: str = "ViT-L-14-336"  # "tiny" = random test model
    clip_pretrained: str = "openai"
    clip_checkpoint: str | None = None
    device: str = "auto"
    # region proposals: SAM's automatic mask generator (stands in for Grounding DINO)
    points_per_side: int = 16  # 16 x 16 point prompts: one per ~5 px of an 84 px frame (SAM's default is 32)
    pred_iou_thresh: float = 0.88  # SAM's defaults
    stability_score_thresh: float = 0.95
    box_nms_thresh: float = 0.7
    # language prompts P^L
    object_name: str = "object"
    anomaly_prompts: tuple[str, ...] = GENERAL_PROMPTS + MANIPULATION_PROMPTS
    normal_prompts: tuple[str, ...] = ("{}",)  # "the object itself": regions CLIP ranks here are dropped
    prompt_template: str = "a photo of {}."
    region_margin: float = 0.1  # crop margin around a region's box, as a fraction of its longer side
    filter_object_like: bool = True
    # property prompts P^P (fractions of the frame's area, on region boxes)
    max_region_area: float = 0.5
    min_region_area: float = 0.0
    k_mask: int = 5
    # saliency prompts P^S
    saliency_top_fraction: float = 0.1  # SAA+: the 400 most dissimilar of 64 x 64 locations
    saliency_weight: float = 3.0  # score * exp(weight * mean saliency)
    stride: int = 1

    @classmethod
    def from_config(cls, config: dict) -> "SAAPlusConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise FgbenchError(f"saa_plus got unknown config keys {unknown}; known keys: {sorted(known)}")
        config = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}  # TOML lists
        cfg = cls(**config)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        V.check_sam_model(self.sam_model)
        V.check_stride("saa_plus", self.stride)
        if not self.anomaly_prompts:
            raise FgbenchError("saa_plus needs at least one anomaly prompt (anomaly_prompts)")
        if not 0.0 <= self.min_region_area < self.max_region_area <= 1.0:
            raise FgbenchError(f"saa_plus needs 0 <= min_region_area < max_region_area <= 1 (fractions of the frame), "
                               f"got {self.min_region_area}, {self.max_region_area}")
        if self.k_mask < 1 or self.points_per_side < 1:
            raise FgbenchError("saa_plus needs k_mask >= 1 and points_per_side >= 1")
        if not 0.0 < self.saliency_top_fraction <= 1.0:
            raise FgbenchError(f"saa_plus saliency_top_fraction must be in (0, 1], got {self.saliency_top_fraction}")
        if "{}" not in self.prompt_template:
            raise FgbenchError(f"saa_plus prompt_template needs a '{{}}' placeholder, got {self.prompt_template!r}")

    @property
    def root(self):
        return V.weights_root(self.weights_dir)

    def texts(self) -> tuple[list[str], list[str]]:
        fill = lambda ps: [self.prompt_template.format(p.format(self.object_name)) for p in ps]  # noqa: E731
        return fill(self.normal_prompts), fill(self.anomaly_prompts)


@register_detector("saa_plus")
class SAAPlus(Detector):
    """SAA+'s hybrid-prompt anomaly map per frame, image score = its maximum (see the module docstring)."""

    consumes = "images"
    needs_pretrained_weights = True
    NOTE = NOTE

    def __init__(self, seed: int = 0, **config):
        super().__init__(seed=seed, **config)
        self.cfg = SAAPlusConfig.from_config(config)
        self.device = V.resolve_device(self.cfg.device)
        self.sam = None
        self.generator = None
        self.clip = None
        self.text_features: torch.Tensor | None = None
        self.n_normal = len(self.cfg.normal_prompts)
        self.last_map: np.ndarray | None = None
        self.last_regions: list[dict] = []
        self._features: torch.Tensor | None = None
        self._t = 0
        self._held = float("nan")

    @property
    def is_tiny(self) -> bool:
        return V.TINY in (self.cfg.sam_model, self.cfg.clip_model)

    @classmethod
    def unavailable_reason(cls, **config) -> str | None:
        cfg = SAAPlusConfig.from_config(config)
        reasons = [r for r in (V.sam_missing(cfg.sam_model, cfg.sam_checkpoint, cfg.root),
                               V.clip_missing(cfg.clip_model, cfg.clip_pretrained, cfg.clip_checkpoint, cfg.root)) if r]
        return "; ".join(reasons) or None

    # -- models ---------------------------------------------------------------------------------------
    def _capture(self, module, inputs, output) -> None:
        self._features = output.detach()

    @torch.no_grad()
    def _ensure_models(self) -> None:
        if self.generator is not None:
            return
        from segment_anything import SamAutomaticMaskGenerator

        c = self.cfg
        self.sam = V.build_sam(c.sam_model, c.sam_checkpoint, c.root, self.device, seed=self.seed)
        self.sam.image_encoder.register_forward_hook(self._capture)  # the embedding feeds the saliency prompt
        self.generator = SamAutomaticMaskGenerator(self.sam, points_per_side=c.points_per_side,
                                                   pred_iou_thresh=c.pred_iou_thresh,
                                                   stability_score_thresh=c.stability_score_thresh,
                                                   box_nms_thresh=c.box_nms_thresh)
        self.clip, tokenizer = V.build_clip(c.clip_model, c.clip_pretrained, c.clip_checkpoint, c.root, self.device,
                                            seed=self.seed + 1)
        normal, anomaly = c.texts()
        tokens = tokenizer(normal + anomaly).to(self.device)
        self.text_features = F.normalize(self.clip.encode_text(tokens).float(), dim=-1)
        self.logit_scale = float(self.clip.logit_scale.exp())

    # -- the hybrid prompts ---------------------------------------------------------------------------
    def _saliency(self, shape: tuple[int, int]) -> np.ndarray:
        """Self-similarity saliency of the last SAM embedding, resized to the frame: for each
        location the mean of its largest (1 - cos)/2 to the other locations."""
        feats = self._features[0]  # (C, h, w) over the padded square input
        H, W = shape
        side = self.sam.image_encoder.img_size
        scale = side / max(H, W)  # ResizeLongestSide: the frame fills the top-left of the square
        gh, gw = feats.shape[1:]
        vh, vw = max(1, int(np.ceil(H * scale / side * gh))), max(1, int(np.ceil(W * scale / side * gw)))
        phi = F.normalize(feats[:, :vh, :vw].reshape(feats.shape[0], -1).T.float(), dim=-1)  # (n, C)
        dissimilarity = 0.5 * (1.0 - phi @ phi.T)
        n = max(1, int(round(self.cfg.saliency_top_fraction * len(phi))))
        saliency = dissimilarity.topk(n, dim=1).values.mean(dim=1).reshape(1, 1, vh, vw)
        return F.interpolate(saliency, size=(H, W), mode="bilinear", align_corners=False)[0, 0].double().cpu().numpy()

    @torch.no_grad()
    def _region_confidence(self, image: np.ndarray, boxes: list[tuple[int, int, int, int]]
                           ) -> tuple[np.ndarray, np.ndarray]:
        """CLIP text-region scores of box crops: (confidence = the largest anomaly-prompt
        probability, object_like = a plain-object prompt ranks first)."""
        H, W = image.shape[:2]
        crops = []
        for x, y, w, h in boxes:
            m = max(2, int(round(self.cfg.region_margin * max(w, h))))
            x0, y0 = max(0, x - m), max(0, y - m)
            x1, y1 = min(W, x + w + m), min(H, y + h + m)
            crops.append(image[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)])
        feats = F.normalize(self.clip.encode_image(V.clip_preprocess(crops, self.clip, self.device)).float(), dim=-1)
        probs = (self.logit_scale * feats @ self.text_features.T).softmax(dim=-1).double().cpu().numpy()
        confidence = probs[:, self.n_normal:].max(axis=1)
        object_like = probs.argmax(axis=1) < self.n_normal
        return confidence, object_like

    @torch.no_grad()
    def anomaly_map(self, image: np.ndarray) -> np.ndarray:
        """(H, W) float64 anomaly map of one frame; the kept regions are in `last_regions`."""
        self._ensure_models()
        image = np.ascontiguousarray(image)
        if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise FgbenchError(f"saa_plus expects an (H, W, 3) uint8 frame, got shape {image.shape} "
                               f"dtype {image.dtype}")
        H, W = image.shape[:2]
        c = self.cfg
        records = self.generator.generate(image)  # the encoder hook stores the embedding
        saliency = self._saliency((H, W))
        # property prompt: area bounds on region boxes (XYWH), as fractions of the frame
        records = [r for r in records
                   if c.min_region_area < r["bbox"][2] * r["bbox"][3] / (H * W) <= c.max_region_area]
        anomaly = np.zeros((H, W), dtype=np.float64)
        self.last_regions = []
        if records:
            boxes = [tuple(int(round(v)) for v in r["bbox"]) for r in records]
            confidence, object_like = self._region_confidence(image, boxes)
            for r, conf, obj in zip(records, confidence, object_like):
                if c.filter_object_like and obj:
                    continue
                mask = np.asarray(r["segmentation"], dtype=bool)
                sal = float(saliency[mask].mean()) if mask.any() else 0.0
                score = float(conf) * float(np.exp(c.saliency_weight * sal))  # saliency re-scoring
                self.last_regions.append({"bbox": r["bbox"], "area": int(r["area"]), "confidence": float(conf),
                                          "saliency": sal, "score": score, "mask": mask})
            # confidence prompt: the k best regions, fused by a score-weighted average
            self.last_regions.sort(key=lambda reg: reg["score"], reverse=True)
            self.last_regions = self.last_regions[:c.k_mask]
            weight = np.ones((H, W), dtype=np.float64)
            for reg in self.last_regions:
                anomaly += reg["mask"] * reg["score"]
                weight += reg["mask"]
            anomaly /= weight
        self.last_map = anomaly
        self.last_saliency = saliency
        return anomaly

    def score_image(self, image: np.ndarray) -> float:
        return float(self.anomaly_map(image).max())

    # -- Detector interface ---------------------------------------------------------------------------
    def fit(self, train: Sequence[Rollout]) -> None:
        """Zero-shot: load SAM and CLIP and encode the prompts; the training rollouts are not used."""
        self._ensure_models()

    def reset(self) -> None:
        if self.generator is None:
            raise FgbenchError("saa_plus is not ready: call fit() before scoring")
        self._t, self._held = 0, float("nan")

    def step(self, frame: Frame) -> float:
        if self._t % self.cfg.stride == 0:
            self._held = self.score_image(V.frame_image(frame, "saa_plus"))
        self._t += 1
        return self._held

    def score(self, rollout: Rollout) -> np.ndarray:
        frames = V.rollout_frames(rollout, "saa_plus")
        self.reset()
        scored = V.strided_indices(len(frames), self.cfg.stride)
        return V.hold(np.array([self.score_image(f) for f in frames[scored]]), len(frames), self.cfg.stride)

    def describe(self) -> dict:
        out = asdict(self.cfg)
        out.update(note=NOTE, tiny_test_model=self.is_tiny)
        return out


__all__ = ["SAAPlus", "SAAPlusConfig", "NOTE", "GENERAL_PROMPTS", "MANIPULATION_PROMPTS"]
