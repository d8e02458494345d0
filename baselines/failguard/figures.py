"""FailGuard's figures for `fgbench report` (`FailGuard.figures`): the paper's Figure 5 (t-SNE of the
embeddings e of every window of one test success and one test failure, beside their scores) and
Figure 7 (a training success's standardised features f⁺ and their trajectory-noise negatives f⁻:
the shell). Both run FailGuard's own code: its `embeddings` (the windows `score` scores), its
standardiser and `_Trajectories.augment`; nothing is re-implemented.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fgbench.figures import FigureContext, FigureEntry, new_figure, save_png

MAX_TSNE_STEPS = 200  # per rollout in Figure 5; longer rollouts are subsampled evenly
MAX_SHELL_STEPS = 120  # positive steps in Figure 7 (each with c negatives)


def noise_negatives(train_successes: list, config: dict, which: int = 0,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Standardised features f⁺ of training success `which` and c = negatives_per_positive noisy
    copies f⁻ of every step, drawn by FailGuard's own augmentation (`_Trajectories.augment`) with
    the standardisation FailGuard.fit computes from the training successes. -> (T, D), (T, c, D)."""
    import torch

    from fgbench.baselines.failguard.detector import FailGuard, _Trajectories

    det = FailGuard(seed=seed, **config)
    det._standardise_fit(train_successes)
    r = train_successes[which]
    f = det.inputs.rollout(r)
    k_hidden = f.shape[1] - r.action_dim
    traj = _Trajectories([f], [0], det.cfg, k_hidden)
    T = len(f)
    x = traj.feats[0][None]  # the whole trajectory as one window: every step gets its own noise
    neg = traj.augment(x, torch.tensor([T - 1]), torch.tensor([0]), torch.tensor([T - 1]),
                       det.cfg.negatives_per_positive, torch.Generator().manual_seed(seed))
    return f, neg[0].permute(1, 0, 2).numpy()


def failguard_figures(det, ctx: FigureContext) -> list[FigureEntry]:
    """Figures 5 and 7 of one cell, from the fitted FailGuard `det` (the cell's seed-0 fit)."""
    cell, config = ctx.cell, det.config
    fig5 = FigureEntry(f"{cell}: FailGuard embeddings of a success and a failure (the paper's Figure 5)")
    fig7 = FigureEntry(f"{cell}: the noise-augmentation shell (the paper's Figure 7)")
    # Figure 7: needs only the training rollouts (FailGuard's standardisation and noise come from them)
    successes = [r for r in ctx.train if r.success]
    if len(successes) < 1:
        fig7.missing = f"the training rollouts of {cell} hold no success"
    else:
        pos, neg = noise_negatives(successes, config, which=0, seed=ctx.seed)
        fig7.file = f"noise_shell_{ctx.slug}.png"
        stats = plot_noise_shell(pos, neg, ctx.out / fig7.file,
                                 f"{cell}: training success seed {successes[0].seed} and its "
                                 "FailGuard negatives")
        fig7.caption = (f"The first training success of {cell} (rollout seed {successes[0].seed}, "
                        f"{len(pos)} steps, {pos.shape[1]}-d features [h, a] standardised as FailGuard does) and "
                        f"{neg.shape[1]} negatives per step drawn by FailGuard's own augmentation "
                        f"(`_Trajectories.augment`, noise `{config.get('noise', 'trajectory')}`: f⁻ = f⁺ + ε, "
                        "ε ~ N(0, σ²) with σ the trajectory's own per-dimension standard deviation). "
                        f"Left: t-SNE of both (at most {MAX_SHELL_STEPS} evenly spaced steps); right: each "
                        f"negative lies a median {stats['median_negative_distance']:.2f} from its own positive, "
                        "while neighbouring positives lie a median "
                        f"{stats['median_positive_spacing']:.2f} apart"
                        + (": the negatives form a shell around the success trajectory rather than filling it."
                           if stats["median_negative_distance"] > stats["median_positive_spacing"] else
                           ": here the negatives do not lie beyond the positives' own spacing (no clear shell)."))
    # Figure 5: the fitted detector and the test rollouts
    success, failure = ctx.test_success, ctx.test_failure
    if success is None or failure is None:
        fig5.missing = (f"needs an in-domain test success and a test failure from the cache; {ctx.test_files}: "
                        f"run {ctx.hint} first")
        return [fig5, fig7]
    fig5.file = f"tsne_{ctx.slug}.png"
    plot_embedding_tsne(det, success, failure, ctx.out / fig5.file, ctx.threshold, f"{cell}: FailGuard seed {ctx.seed}")
    fig5.caption = (f"FailGuard (seed {ctx.seed}, the fit the detection protocol cached) embeds the window ending at "
                    f"every step of two test rollouts of {cell}: the first in-domain success (rollout seed "
                    f"{success.seed}) and the first failure in test order (condition "
                    f"`{failure.condition}`, rollout seed {failure.seed}), not "
                    "chosen by score. Left: t-SNE of the unit-normalised embeddings e (at most "
                    f"{MAX_TSNE_STEPS} evenly spaced windows per rollout), shade = step; right: the same rollouts' "
                    "scores σ(ŷ)" + (" and the threshold τ." if np.isfinite(ctx.threshold) else
                                     f"; τ is undefined here ({ctx.threshold_reason or 'not finite'})."))
    return [fig5, fig7]


def _tsne(x: np.ndarray, seed: int = 0) -> np.ndarray:
    from sklearn.manifold import TSNE

    perplexity = float(min(30.0, max(2.0, (len(x) - 1) / 3)))
    return TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(x)


def _stride(n: int, most: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, most)).round().astype(int))


def plot_embedding_tsne(det, success, failure, path: Path, threshold: float, title: str) -> None:
    """Figure 5: t-SNE of e over the windows of one success and one failure (unit-normalised, as
    the contrastive loss sees them), coloured by time; beside it, the two rollouts' scores."""
    emb_s, score_s = det.embeddings(success)
    emb_f, score_f = det.embeddings(failure)
    keep_s, keep_f = _stride(len(emb_s), MAX_TSNE_STEPS), _stride(len(emb_f), MAX_TSNE_STEPS)
    e = np.concatenate([emb_s[keep_s], emb_f[keep_f]])
    e = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
    xy = _tsne(e)
    xy_s, xy_f = xy[: len(keep_s)], xy[len(keep_s):]
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    fig = new_figure(12, 5)
    ax, sax = fig.subplots(1, 2, width_ratios=[1.3, 1])
    for pts, keep, cmap, marker, name in ((xy_s, keep_s, "Blues", "o", "success"),
                                          (xy_f, keep_f, "Reds", "^", "failure")):
        shades = ListedColormap(colormaps[cmap](np.linspace(0.3, 1.0, 256)))  # no near-white points
        ax.plot(pts[:, 0], pts[:, 1], color="lightgrey", lw=0.6, zorder=1)
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=keep, cmap=shades, marker=marker, s=16, zorder=2, label=name)
        cb = fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.01)
        cb.set_label(f"{name}: step", fontsize=8)
        ax.annotate("start", pts[0], fontsize=7)
        ax.annotate("end", pts[-1], fontsize=7)
    ax.set(title="t-SNE of FailGuard embeddings e (one point per window)", xticks=[], yticks=[])
    ax.legend(fontsize=8)
    sax.plot(score_s, color="tab:blue", label="success")
    sax.plot(score_f, color="tab:red", label="failure")
    if np.isfinite(threshold):
        sax.axhline(threshold, color="black", ls="--", lw=1, label="τ")
    sax.set(title="their FailGuard scores", xlabel="step", ylabel="score")
    sax.grid(alpha=0.3)
    sax.legend(fontsize=8)
    fig.suptitle(title)
    save_png(fig, path)


def plot_noise_shell(pos: np.ndarray, neg: np.ndarray, path: Path, title: str) -> dict:
    """Figure 7: t-SNE of a success's f⁺ and its negatives f⁻; beside it, how far each negative
    lies from its own positive against how close the trajectory's positives are to one another."""
    keep = _stride(len(pos), MAX_SHELL_STEPS)
    p, n = pos[keep], neg[keep]  # (P, D), (P, c, D)
    c = n.shape[1]
    flat = n.reshape(-1, n.shape[-1])
    xy = _tsne(np.concatenate([p, flat]))
    xy_p, xy_n = xy[: len(p)], xy[len(p):]
    # distances over every step (the plot shows a subsample)
    from sklearn.neighbors import NearestNeighbors

    d_own = np.linalg.norm(neg - pos[:, None], axis=-1).ravel()
    spacing = (NearestNeighbors(n_neighbors=2).fit(pos).kneighbors(pos)[0][:, 1] if len(pos) > 1
               else np.zeros(0))
    fig = new_figure(12, 5)
    ax, hax = fig.subplots(1, 2, width_ratios=[1.3, 1])
    ax.scatter(xy_n[:, 0], xy_n[:, 1], s=7, color="tab:red", alpha=0.45, label=f"f⁻ (trajectory noise, {c} per step)")
    sc = ax.scatter(xy_p[:, 0], xy_p[:, 1], s=14, c=keep, cmap="viridis", label="f⁺ (success steps)", zorder=3)
    fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.01).set_label("f⁺: step", fontsize=8)
    ax.set(title="t-SNE of standardised features", xticks=[], yticks=[])
    ax.legend(fontsize=8)
    bins = np.linspace(0, max(d_own.max(), spacing.max(initial=0)) * 1.05, 40)
    hax.hist(spacing, bins=bins, color="tab:green", alpha=0.6, label="f⁺ to nearest other f⁺")
    hax.hist(d_own, bins=bins, color="tab:red", alpha=0.6, label="f⁻ to its own f⁺")
    hax.set(title="distances in the standardised feature space", xlabel="Euclidean distance", ylabel="count")
    hax.legend(fontsize=8)
    hax.grid(alpha=0.3)
    fig.suptitle(title)
    save_png(fig, path)
    return {"median_negative_distance": float(np.median(d_own)),
            "median_positive_spacing": float(np.median(spacing)) if len(spacing) else math.nan}
