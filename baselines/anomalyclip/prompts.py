"""AnomalyCLIP's text side: the pieces of CLIP's text encoder the prompt learner needs, and the two
learnable object-agnostic prompts (context vectors plus learnable tokens inside the encoder)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fgbench.errors import FgbenchError

PROMPTS_FORMAT = "fgbench.anomalyclip.prompts/1"  # of the files save_prompts writes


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
