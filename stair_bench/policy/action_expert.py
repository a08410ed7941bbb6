"""The action expert: a DiT that denoises an action chunk by flow matching.

Flow matching (rectified flow): for a chunk a (H, D) and noise e ~ N(0, I), x_s = (1 - s) e + s a
moves from noise (s = 0) to data (s = 1) with velocity v = a - e; the network learns v from
(x_s, s, conditioning). Flow times are drawn from a Beta distribution that puts more of them
near the noisy end (as pi0 does), and sampling integrates a few Euler steps from noise.

Each block: AdaLN (scale, shift, gate from the flow-time embedding) around self-attention over
the H action tokens, cross-attention to the conditioning tokens (observation tokens plus the
query module's), and an MLP.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from stair_bench.policy.attention import Attention


def time_embedding(s: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of flow times s in [0, 1], (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=s.device, dtype=torch.float32) / half)
    angles = 100.0 * s.float()[:, None] * freqs[None]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class DiTBlock(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn = Attention(dim, heads)
        self.norm_cross = nn.LayerNorm(dim)
        self.cross = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, context: torch.Tensor, kv: torch.Tensor | None = None
    ) -> torch.Tensor:
        s1, b1, g1, s2, b2, g2 = self.ada(t).unsqueeze(1).chunk(6, dim=-1)
        h = self.norm1(x) * (1 + s1) + b1
        x = x + g1 * self.attn.attend(h)
        h = self.norm_cross(x)
        x = x + self.cross.attend(h, context, kv)
        h = self.norm2(x) * (1 + s2) + b2
        return x + g2 * self.mlp(h)


class ActionExpert(nn.Module):
    """Velocity field v(x_s, s | context) over (B, H, action_dim) chunks."""

    def __init__(
        self, action_dim: int = 14, horizon: int = 16, dim: int = 128, layers: int = 4, heads: int = 4
    ) -> None:
        super().__init__()
        self.action_dim, self.horizon, self.dim = action_dim, horizon, dim
        self.inp = nn.Linear(action_dim, dim)
        self.pos = nn.Parameter(torch.randn(horizon, dim) * 0.02)
        self.time = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.blocks = nn.ModuleList(DiTBlock(dim, heads) for _ in range(layers))
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.out = nn.Linear(dim, action_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(
        self, x: torch.Tensor, s: torch.Tensor, context: torch.Tensor, kv: list[torch.Tensor] | None = None
    ) -> torch.Tensor:
        """`kv`: the blocks' projections of `context` (`keys_values`), when a sampler has them."""
        h = self.inp(x) + self.pos[: x.shape[1]]
        t = self.time(time_embedding(s, self.dim))
        for i, block in enumerate(self.blocks):
            h = block(h, t, context, None if kv is None else kv[i])
        return self.out(self.norm(h))

    def keys_values(self, context: torch.Tensor) -> list[torch.Tensor]:
        """Each block's cross-attention keys and values of `context`: the same at every flow
        step of a sample, so the sampler projects them once rather than `steps` times."""
        return [block.cross.keys_values(context) for block in self.blocks]


class FlowMatching:
    """Training loss and sampler of a velocity-field model (see the module docstring)."""

    def __init__(self, time_alpha: float = 1.5, steps: int = 10) -> None:
        self.time_alpha = time_alpha
        self.steps = steps

    def loss(
        self,
        model: ActionExpert,
        actions: torch.Tensor,
        context: torch.Tensor,
        mask: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Per-sample flow-matching loss (B,): mean squared velocity error over the valid steps.
        Times and noise come from `generator` (the run's checkpointed one; None: torch's global)."""
        b = actions.shape[0]
        # s ~ Beta(alpha, 1) by its inverse CDF, u^(1/alpha): near 1 for alpha 1.5; 1 - s puts
        # more training near the noisy end. Drawn from `generator`, which torch's Beta cannot.
        u = torch.rand(b, generator=generator, device=actions.device)
        s = (1.0 - u.pow(1.0 / self.time_alpha)).clamp(1e-3, 1.0)
        noise = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
        x = (1 - s)[:, None, None] * noise + s[:, None, None] * actions
        err = (model(x, s, context) - (actions - noise)).pow(2).mean(dim=-1)  # (B, H)
        if mask is None:
            return err.mean(dim=-1)
        m = mask.float()
        return (err * m).sum(dim=-1) / m.sum(dim=-1).clamp(min=1.0)

    @torch.no_grad()
    def sample(
        self,
        model: ActionExpert,
        context: torch.Tensor,
        generator: torch.Generator | list[torch.Generator] | None = None,
    ) -> torch.Tensor:
        """A chunk per context: Euler steps from noise (s = 0) to data (s = 1). `generator`: one
        for the batch, or one per context (a batch of rollouts, each drawing its own noise as it
        would alone)."""
        b = context.shape[0]
        shape = (model.horizon, model.action_dim)
        if isinstance(generator, (list, tuple)):
            if len(generator) != b:
                raise ValueError(f"{len(generator)} generators for a batch of {b}")
            x = torch.cat([torch.randn(1, *shape, generator=g, device=context.device) for g in generator])
        else:
            x = torch.randn(b, *shape, generator=generator, device=context.device)
        ds = 1.0 / self.steps
        kv = model.keys_values(context)
        for k in range(self.steps):
            s = torch.full((b,), k * ds, device=context.device)
            x = x + ds * model(x, s, context, kv)
        return x
