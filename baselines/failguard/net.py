"""FailGuard's network and its losses: a causal transformer over a window of standardised steps
[h, a] -> embedding e (the output at the window's last step) and logit ŷ; the supervised
contrastive and InfoNCE terms of the loss (see the package docstring for the formulas)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

if TYPE_CHECKING:
    from fgbench.baselines.failguard.detector import FailGuardConfig


class FailGuardNet(nn.Module):
    def __init__(self, feature_dim: int, cfg: FailGuardConfig, squash: float = 0.0):
        super().__init__()
        self.window = cfg.window
        self.squash = float(squash)  # > 0: inputs pass through squash * tanh(x / squash) first
        self.input_map = nn.Linear(feature_dim, cfg.hidden_dim)
        self.position = nn.Embedding(cfg.window, cfg.hidden_dim)
        layer = nn.TransformerEncoderLayer(cfg.hidden_dim, cfg.heads, cfg.ffn_dim, cfg.dropout, batch_first=True,
                                           norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.hidden_dim)
        self.head = nn.Linear(cfg.hidden_dim, 1)
        self.register_buffer("causal", nn.Transformer.generate_square_subsequent_mask(cfg.window), persistent=False)

    def embed_all(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, L, D) windows starting at position 0 -> (B, L, hidden) causal embeddings: the
        output at position p depends on steps 0..p only, so right-padding never leaks."""
        length = x.shape[1]
        if self.squash > 0:
            x = self.squash * torch.tanh(x / self.squash)
        h = self.input_map(x) + self.position.weight[:length]
        return self.norm(self.transformer(h, mask=self.causal[:length, :length], is_causal=True))

    def forward(self, x: torch.Tensor, last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Embedding e and logit ŷ at each window's last real step (`last`: (B,) indices)."""
        e = self.embed_all(x)[torch.arange(len(x)), last]
        return e, self.head(e).squeeze(-1)


def supcon_loss(z: torch.Tensor, labels: torch.Tensor, tau: float) -> torch.Tensor:
    """Supervised contrastive loss with the successes (label 0) as anchors.

    Simulated failures are only pushed away from successes, never pulled towards each other:
    noise in every direction is no class to cluster, and asking it to be one collapses the
    embedding (measured: cos(e+, e-) -> 0.94 and the BCE head at chance).
    """
    z = F.normalize(z, dim=-1)
    sim = z @ z.T / tau
    n = len(z)
    self_mask = torch.eye(n, dtype=torch.bool)
    sim = sim.masked_fill(self_mask, -1e9)
    log_prob = sim - torch.logsumexp(sim, dim=1, keepdim=True)
    anchors = labels == 0
    positive = (labels[:, None] == labels[None, :]) & ~self_mask & anchors[:, None]
    counts = positive.sum(1)
    keep = counts > 0
    return -((log_prob * positive).sum(1)[keep] / counts[keep]).mean()


def infonce_loss(z_pos: torch.Tensor, z_neg: torch.Tensor, tau: float) -> torch.Tensor:
    """z_pos: (B, d); z_neg: (B, c, d)."""
    z_pos, z_neg = F.normalize(z_pos, dim=-1), F.normalize(z_neg, dim=-1)
    other = z_pos.roll(1, dims=0)  # another success window of the batch as the positive
    pos = (z_pos * other).sum(-1, keepdim=True) / tau
    neg = torch.einsum("bd,bcd->bc", z_pos, z_neg) / tau
    logits = torch.cat([pos, neg], dim=1)
    return F.cross_entropy(logits, torch.zeros(len(z_pos), dtype=torch.long))
