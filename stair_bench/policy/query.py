"""The query module: a Q-Former that reads a token sequence into K conditioning tokens.

Learned queries alternate self-attention among themselves and cross-attention to the input
tokens, each followed by an MLP (pre-norm residual blocks). The baseline learns it through
the action loss alone; STAIR's Stage II trains it to predict the dynamic condition.
"""

from __future__ import annotations

import torch
from torch import nn

from stair_bench.policy.attention import Attention


class QFormerBlock(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm_self, self.norm_cross, self.norm_mlp = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.self_attn = Attention(dim, heads)
        self.cross_attn = Attention(dim, heads)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, q: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        h = self.norm_self(q)
        q = q + self.self_attn.attend(h)
        h = self.norm_cross(q)
        q = q + self.cross_attn.attend(h, context)
        return q + self.mlp(self.norm_mlp(q))


class QFormer(nn.Module):
    """(B, N, dim) tokens -> (B, n_queries, dim) tokens."""

    def __init__(self, dim: int = 128, n_queries: int = 8, layers: int = 2, heads: int = 4) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(n_queries, dim) * 0.02)
        self.blocks = nn.ModuleList(QFormerBlock(dim, heads) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, context: torch.Tensor) -> torch.Tensor:
        q = self.queries.unsqueeze(0).expand(context.shape[0], -1, -1)
        for block in self.blocks:
            q = block(q, context)
        return self.norm(q)
