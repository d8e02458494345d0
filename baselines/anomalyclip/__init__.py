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

The package: prompts.py (CLIP's text tower and the learnable object-agnostic prompts),
detector.py (the config and the AnomalyCLIP detector, with learn_prompts / save_prompts /
load_prompts) and training.py (MVTec AD as the auxiliary training set).
"""

from __future__ import annotations

from fgbench.baselines.anomalyclip.detector import PROMPT_MODES, AnomalyCLIP, AnomalyCLIPConfig
from fgbench.baselines.anomalyclip.prompts import PROMPTS_FORMAT, ObjectAgnosticPrompts
from fgbench.baselines.anomalyclip.training import labelled_images_from_mvtec, learn_prompts_from_mvtec

__all__ = ["PROMPTS_FORMAT", "PROMPT_MODES", "AnomalyCLIP", "AnomalyCLIPConfig", "ObjectAgnosticPrompts",
           "labelled_images_from_mvtec", "learn_prompts_from_mvtec"]
