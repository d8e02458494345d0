"""Shared plumbing of the image-level baselines (anomalyclip, saa_plus): where pretrained weights
live, how they are found without building a model, how they are loaded, tiny random stand-ins for
tests, and frame preprocessing.

Weights directory: the detector config's `weights_dir`, else the environment variable
FGBENCH_WEIGHTS, else ~/.cache/fgbench/weights. Inside it:

    open_clip/     open_clip's download cache (`cache_dir=`), i.e. the Hugging Face hub layout
                   models--<org>--<repo>/snapshots/<commit>/<file> for hub-hosted tags, or the
                   bare file for URL-hosted ones
    sam/           the official Segment Anything checkpoints (sam_vit_h_4b8939.pth, ...)
    anomalyclip/   learned AnomalyCLIP prompts (see baselines/anomalyclip/)

Availability checks (`*_missing`) only look at files; they never build a model or touch the
network. Loading goes through the libraries' own entry points: `open_clip.create_model(name,
pretrained=<local checkpoint file>)` and `segment_anything.sam_model_registry[type](checkpoint=)`.

"tiny" models are randomly initialised, a few layers wide, and exist so tests can run the whole
scoring path in seconds without weights. They are never a default and never a result.
"""

from __future__ import annotations

import contextlib
import os
import zipfile
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from fgbench.data import Frame, Rollout
from fgbench.errors import FgbenchError

WEIGHTS_ENV = "FGBENCH_WEIGHTS"
DEFAULT_WEIGHTS_DIR = "~/.cache/fgbench/weights"
TINY = "tiny"

# Official Segment Anything checkpoints (github.com/facebookresearch/segment-anything, "Model Checkpoints").
SAM_CHECKPOINTS = {
    "vit_h": ("sam_vit_h_4b8939.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth", "2.4 GB"),
    "vit_l": ("sam_vit_l_0b3195.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_l_0b3195.pth", "1.2 GB"),
    "vit_b": ("sam_vit_b_01ec64.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_b_01ec64.pth", "375 MB"),
}
SAM_MODELS = (*SAM_CHECKPOINTS, TINY)

# open_clip's Hugging Face file names (open_clip.constants.HF_WEIGHTS_NAME / HF_SAFE_WEIGHTS_NAME)
_HF_WEIGHTS = "open_clip_pytorch_model.bin"
_HF_SAFE_WEIGHTS = "open_clip_model.safetensors"


# -- locations ------------------------------------------------------------------------------------
def weights_root(weights_dir: str | os.PathLike | None = None) -> Path:
    """The weights directory: `weights_dir`, else $FGBENCH_WEIGHTS, else ~/.cache/fgbench/weights."""
    chosen = weights_dir if weights_dir not in (None, "") else os.environ.get(WEIGHTS_ENV) or DEFAULT_WEIGHTS_DIR
    return Path(chosen).expanduser()


def clip_cache_dir(root: Path) -> Path:
    return root / "open_clip"


def _tag_config(model: str, pretrained: str) -> dict:
    """open_clip's pretrained config of (model, tag); FgbenchError naming the known ones otherwise."""
    import open_clip

    if model not in open_clip.list_models():
        raise FgbenchError(f"unknown CLIP model {model!r}; use an open_clip architecture (open_clip.list_models(), "
                           f"e.g. 'ViT-L-14-336', 'ViT-B-16') or {TINY!r} (a random test model)")
    cfg = open_clip.get_pretrained_cfg(model, pretrained)
    if not cfg:
        tags = open_clip.list_pretrained_tags_by_model(model)
        raise FgbenchError(f"CLIP {model} has no pretrained tag {pretrained!r}; known tags: "
                           f"{', '.join(tags) or '(none)'}; or pass clip_checkpoint=<a local checkpoint file>")
    return cfg


def find_clip_checkpoint(model: str, pretrained: str, root: Path) -> Path | None:
    """The local file open_clip would load for (model, tag) from cache_dir=<root>/open_clip, or None.
    Only looks at files (the Hugging Face cache layout, or the URL's file name)."""
    cfg = _tag_config(model, pretrained)
    cache = clip_cache_dir(root)
    hub = cfg.get("hf_hub", "")
    if hub:
        from huggingface_hub import try_to_load_from_cache

        repo_id, filename = os.path.split(hub)
        names = [filename] if filename else [_HF_WEIGHTS]
        if names[0] == _HF_WEIGHTS:
            names.insert(0, _HF_SAFE_WEIGHTS)
        elif names[0].endswith((".bin", ".pth")):
            names.insert(0, names[0][:-4] + ".safetensors")
        for name in names:
            found = try_to_load_from_cache(repo_id, name, cache_dir=str(cache))
            if isinstance(found, str) and Path(found).is_file():
                return Path(found)
    url = cfg.get("url", "")
    if url:
        candidate = cache / os.path.basename(url)
        if candidate.is_file():
            return candidate
    return None


def clip_download_hint(model: str, pretrained: str, root: Path) -> str:
    cache = clip_cache_dir(root)
    return (f"download it on a machine with internet with `python -c \"import open_clip; "
            f"open_clip.create_model_and_transforms('{model}', pretrained='{pretrained}', cache_dir='{cache}')\"` "
            f"and set {WEIGHTS_ENV} (or config weights_dir) to {root}, or pass clip_checkpoint=<file>")


def clip_missing(model: str, pretrained: str, checkpoint: str | None, root: Path) -> str | None:
    """Why the CLIP weights cannot be loaded here (cheap: file checks only), or None."""
    if model == TINY:
        return None
    if checkpoint:
        if not Path(checkpoint).expanduser().is_file():
            return f"weights missing: CLIP checkpoint file {checkpoint} does not exist; " + clip_download_hint(
                model, pretrained, root)
        return None
    if find_clip_checkpoint(model, pretrained, root) is None:
        return (f"weights missing: CLIP {model} {pretrained!r} not found in {clip_cache_dir(root)}; "
                + clip_download_hint(model, pretrained, root))
    return None


def sam_checkpoint_path(model_type: str, checkpoint: str | None, root: Path) -> Path:
    check_sam_model(model_type)
    if checkpoint:
        return Path(checkpoint).expanduser()
    return root / "sam" / SAM_CHECKPOINTS[model_type][0]


def check_sam_model(model_type: str) -> None:
    if model_type not in SAM_MODELS:
        raise FgbenchError(f"unknown SAM model type {model_type!r}; choose from {SAM_MODELS} "
                           f"('{TINY}' is a random test model)")


def sam_missing(model_type: str, checkpoint: str | None, root: Path) -> str | None:
    if model_type == TINY:
        return None
    path = sam_checkpoint_path(model_type, checkpoint, root)
    if path.is_file():
        return None
    return (f"weights missing: SAM {model_type} checkpoint {SAM_CHECKPOINTS[model_type][0]} not found at {path}; "
            + sam_download_hint(model_type, root))


def sam_download_hint(model_type: str, root: Path) -> str:
    name, url, size = SAM_CHECKPOINTS[model_type]
    target = root / "sam" / name
    return (f"download it ({size}) on a machine with internet with `mkdir -p {target.parent} && curl -L -o {target} "
            f"{url}` and set {WEIGHTS_ENV} (or config weights_dir) to {root}, or pass sam_checkpoint=<file>")


# -- sanity checks on weight files (cheap, before building a large model) ------------------------
def _check_checkpoint_file(path: Path, what: str, hint: str) -> None:
    if not path.is_file():
        raise FgbenchError(f"{what} checkpoint {path} does not exist; {hint}")
    if path.suffix == ".safetensors":
        try:
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as f:
                f.keys()
        except Exception as exc:
            raise FgbenchError(f"{what} checkpoint {path} is not a readable safetensors file ({exc}); "
                               f"it may be truncated: {hint}") from exc
    elif not zipfile.is_zipfile(path):
        raise FgbenchError(f"{what} checkpoint {path} is not a PyTorch checkpoint (not a torch.save zip archive); "
                           f"it may be truncated or an HTML error page: {hint}")


def _short(exc: Exception, limit: int = 300) -> str:
    text = f"{type(exc).__name__}: {exc}".replace("\n", " ")
    return text if len(text) <= limit else text[:limit] + " ..."


# -- CLIP -----------------------------------------------------------------------------------------
def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except RuntimeError as exc:
        raise FgbenchError(f"unknown device {device!r}; use 'auto', 'cpu' or 'cuda[:i]'") from exc


@contextlib.contextmanager
def seeded(seed: int):
    """Seed torch's CPU generator inside the block only (global RNG state is restored after)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


# A tiny CLIP: open_clip's own CLIP class with a small vision and text config. 32 tokens of context
# so the paper's 12 learnable context tokens plus "damaged object." still fit.
TINY_CLIP = dict(
    embed_dim=32,
    vision_cfg=dict(image_size=32, patch_size=8, width=64, layers=2, head_width=32),
    text_cfg=dict(context_length=32, vocab_size=49408, width=64, heads=2, layers=2),
)


def build_clip(model: str, pretrained: str, checkpoint: str | None, root: Path, device: torch.device,
               image_size: int | None = None, seed: int = 0):
    """(model, tokenizer) in eval mode with frozen parameters. `model="tiny"` builds a random tiny CLIP."""
    import open_clip

    if model == TINY:
        with seeded(seed):
            clip = open_clip.CLIP(**TINY_CLIP)
        open_clip.set_model_preprocess_cfg(clip, {"size": clip.visual.image_size, "mean": open_clip.OPENAI_DATASET_MEAN,
                                                   "std": open_clip.OPENAI_DATASET_STD, "interpolation": "bicubic",
                                                   "resize_mode": "shortest"})
        tokenizer = open_clip.SimpleTokenizer(context_length=TINY_CLIP["text_cfg"]["context_length"])
    else:
        if checkpoint:
            cfg = open_clip.get_pretrained_cfg(model, pretrained) or {}
        else:
            cfg = _tag_config(model, pretrained)
        path = Path(checkpoint).expanduser() if checkpoint else find_clip_checkpoint(model, pretrained, root)
        hint = clip_download_hint(model, pretrained, root)
        if path is None:
            raise FgbenchError(f"weights missing: CLIP {model} {pretrained!r} not found in {clip_cache_dir(root)}; "
                               + hint)
        _check_checkpoint_file(path, f"CLIP {model}", hint)
        preprocess = {k: cfg[k] for k in ("mean", "std", "interpolation", "resize_mode") if k in cfg}
        try:
            # A local file as `pretrained`: open_clip loads it without touching the network. The tag's
            # QuickGELU flag must be applied by hand (open_clip only warns on a mismatch).
            clip = open_clip.create_model(model, pretrained=str(path), device=device,
                                          force_quick_gelu=bool(cfg.get("quick_gelu", False)),
                                          force_image_size=image_size, force_preprocess_cfg=preprocess or None)
        except Exception as exc:
            raise FgbenchError(f"could not load CLIP {model} from {path} ({_short(exc)}); the file may be "
                               f"truncated or for another architecture: {hint}") from exc
        tokenizer = open_clip.get_tokenizer(model)
    clip = clip.to(device).eval()
    clip.requires_grad_(False)
    return clip, tokenizer


def clip_image_size(clip) -> tuple[int, int]:
    size = clip.visual.preprocess_cfg.get("size", clip.visual.image_size)
    return (size, size) if isinstance(size, int) else tuple(size)


def clip_preprocess(images: np.ndarray | list[np.ndarray], clip, device: torch.device) -> torch.Tensor:
    """(N, H, W, 3) uint8 (or a list of differently sized ones) -> (N, 3, h, w) float, CLIP's own
    transform on tensors: resize the shortest side to the model's size (bicubic), centre crop, scale
    to [0, 1], normalise with the model's mean/std."""
    cfg = clip.visual.preprocess_cfg
    out_h, out_w = clip_image_size(clip)
    mean = torch.tensor(cfg["mean"], device=device).view(1, 3, 1, 1)
    std = torch.tensor(cfg["std"], device=device).view(1, 3, 1, 1)
    mode = "bilinear" if cfg.get("interpolation") == "bilinear" else "bicubic"
    batch = []
    for img in images:
        img = np.asarray(img)
        if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
            raise FgbenchError(f"expected an (H, W, 3) uint8 image, got shape {img.shape} dtype {img.dtype}")
        x = torch.from_numpy(np.ascontiguousarray(img)).to(device).permute(2, 0, 1)[None].float() / 255.0
        h, w = x.shape[-2:]
        scale = max(out_h / h, out_w / w)
        new_h, new_w = max(out_h, round(h * scale)), max(out_w, round(w * scale))
        if (new_h, new_w) != (h, w):
            x = F.interpolate(x, size=(new_h, new_w), mode=mode, align_corners=False, antialias=scale < 1)
        top, left = (new_h - out_h) // 2, (new_w - out_w) // 2
        batch.append(x[..., top:top + out_h, left:left + out_w].clamp(0.0, 1.0))
    return (torch.cat(batch) - mean) / std


# -- SAM ------------------------------------------------------------------------------------------
def build_sam(model_type: str, checkpoint: str | None, root: Path, device: torch.device, seed: int = 0):
    """A Segment Anything model in eval mode: the official checkpoint through
    `sam_model_registry[model_type](checkpoint=...)`, or a random tiny one for tests."""
    check_sam_model(model_type)
    if model_type == TINY:
        from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

        img, patch, dim = 64, 8, 32
        with seeded(seed):
            sam = Sam(
                image_encoder=ImageEncoderViT(img_size=img, patch_size=patch, embed_dim=dim, depth=2, num_heads=2,
                                              mlp_ratio=2.0, out_chans=dim, qkv_bias=True, use_rel_pos=True,
                                              window_size=4, global_attn_indexes=(1,),
                                              norm_layer=partial(torch.nn.LayerNorm, eps=1e-6)),
                prompt_encoder=PromptEncoder(embed_dim=dim, image_embedding_size=(img // patch, img // patch),
                                             input_image_size=(img, img), mask_in_chans=4),
                mask_decoder=MaskDecoder(num_multimask_outputs=3, transformer_dim=dim, iou_head_depth=2,
                                         iou_head_hidden_dim=dim,
                                         transformer=TwoWayTransformer(depth=1, embedding_dim=dim, mlp_dim=64,
                                                                       num_heads=2)),
            )
    else:
        from segment_anything import sam_model_registry

        path = sam_checkpoint_path(model_type, checkpoint, root)
        hint = sam_download_hint(model_type, root)
        _check_checkpoint_file(path, f"SAM {model_type}", hint)
        try:
            sam = sam_model_registry[model_type](checkpoint=str(path))
        except Exception as exc:
            files = ", ".join(f"{k}: {v[0]}" for k, v in SAM_CHECKPOINTS.items())
            raise FgbenchError(f"could not load SAM {model_type} from {path} ({_short(exc)}); the file may "
                               f"be truncated or for another model type ({files})") from exc
    sam = sam.to(device).eval()
    sam.requires_grad_(False)
    return sam


# -- frames ---------------------------------------------------------------------------------------
def frame_image(frame: Frame, name: str) -> np.ndarray:
    if frame.image is None:
        raise FgbenchError(f"{name} reads camera images but frame {frame.t} has none; record rollouts with frames "
                           "(record_frames=True, or the image modality) and load them with_frames=True")
    return np.asarray(frame.image)


def rollout_frames(rollout: Rollout, name: str) -> np.ndarray:
    if rollout.frames is None:
        raise FgbenchError(f"{name} reads camera images but the rollout has no frames; record rollouts with frames "
                           "(record_frames=True, or the image modality) and load them with_frames=True")
    return np.asarray(rollout.frames)


def check_stride(name: str, stride: int) -> None:
    if int(stride) < 1:
        raise FgbenchError(f"{name} stride must be >= 1 (score every k-th frame, hold in between), got {stride}")


def strided_indices(n: int, stride: int) -> np.ndarray:
    """Steps that are scored when every `stride`-th frame is scored (0, k, 2k, ...); the others hold."""
    return np.arange(0, n, stride)


def hold(values: np.ndarray, n: int, stride: int) -> np.ndarray:
    """Per-step scores from the scored steps' values: step t gets the value of step stride*(t // stride)."""
    return np.asarray(values, dtype=np.float64)[np.arange(n) // stride]
