"""The paper's auxiliary training set for AnomalyCLIP's prompts: MVTec AD's test split."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from fgbench.baselines import _vision as V
from fgbench.baselines.anomalyclip.detector import AnomalyCLIP
from fgbench.errors import FgbenchError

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
