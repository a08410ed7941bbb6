"""Multi-head attention for the policies' short token sequences, batch first throughout.

`Attention` is `nn.MultiheadAttention` (same parameters, initialisation and state dict, so
checkpoints load either way) with a forward that stays in (B, L, D) layout: torch's own
forward moves to (L, B, D) and back, and on a CPU those copies cost more than the attention
itself at these sizes (16-40 tokens, width 64-256). It also splits the key/value projection
out (`keys_values`), so that a sampler that calls the same block ten times on one context
projects the context once.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Attention(nn.MultiheadAttention):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__(dim, heads, batch_first=True)

    def _heads(self, x: torch.Tensor, parts: int) -> torch.Tensor:
        """(B, L, parts * D) -> (parts, B, heads, L, D / heads)."""
        b, length = x.shape[:2]
        return x.view(b, length, parts, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)

    def keys_values(self, context: torch.Tensor) -> torch.Tensor:
        """The projected keys and values of `context` (B, N, D): (2, B, heads, N, D / heads)."""
        d = self.embed_dim
        return self._heads(F.linear(context, self.in_proj_weight[d:], self.in_proj_bias[d:]), 2)

    def attend(
        self, x: torch.Tensor, context: torch.Tensor | None = None, kv: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Self-attention of `x` (B, L, D) when no context is given, else cross-attention to
        `context` (B, N, D) or to its projection `kv` (from `keys_values`)."""
        b, length, d = x.shape
        if context is None and kv is None:
            q, k, v = self._heads(F.linear(x, self.in_proj_weight, self.in_proj_bias), 3)
        else:
            q = self._heads(F.linear(x, self.in_proj_weight[:d], self.in_proj_bias[:d]), 1)[0]
            k, v = self.keys_values(context) if kv is None else kv
        out = F.scaled_dot_product_attention(q, k, v)  # (B, heads, L, D / heads)
        return self.out_proj(out.transpose(1, 2).reshape(b, length, d))
