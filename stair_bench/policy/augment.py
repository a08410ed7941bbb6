"""Image augmentation for training image policies: random shift and mild colour jitter.

Random shift (DrQ; Diffusion Policy's random crop): each image is padded by `pad` pixels
(edge pixels repeated) and cropped back to its size at a random offset, so a policy cannot key
on exact pixel positions of a few demos' scenes. Colour jitter: a brightness and a contrast
factor per image in [1 - jitter, 1 + jitter]. Both draw from the policy's training generator
(`Policy.noise`, checkpointed), so a resumed run augments exactly as the uninterrupted one;
evaluation never augments (`Policy.augmented` only acts in training mode).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

SHIFT_PAD = 4  # pixels at 64 x 64 (DrQ pads 4 at 84 x 84)
JITTER = 0.1


def augment_images(
    images: torch.Tensor, generator: torch.Generator | None, pad: int = SHIFT_PAD, jitter: float = JITTER
) -> torch.Tensor:
    """(B, cams, H, W, 3) uint8 -> the same shape and dtype, shifted and jittered per image."""
    b, cams, h, w, _ = images.shape
    n = b * cams
    x = images.reshape(n, h, w, 3).permute(0, 3, 1, 2).float()  # (n, 3, H, W)
    if pad > 0:
        padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
        dy = torch.randint(0, 2 * pad + 1, (n,), generator=generator, device=images.device)
        dx = torch.randint(0, 2 * pad + 1, (n,), generator=generator, device=images.device)
        rows = (dy[:, None] + torch.arange(h, device=images.device))[:, :, None]  # (n, H, 1)
        cols = (dx[:, None] + torch.arange(w, device=images.device))[:, None, :]  # (n, 1, W)
        idx = torch.arange(n, device=images.device)[:, None, None]
        x = padded.permute(0, 2, 3, 1)[idx, rows, cols].permute(0, 3, 1, 2)  # (n, 3, H, W)
    if jitter > 0:
        u = torch.rand(n, 2, generator=generator, device=images.device) * 2 - 1
        brightness, contrast = 1 + jitter * u[:, 0], 1 + jitter * u[:, 1]
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * contrast[:, None, None, None] + mean * brightness[:, None, None, None]
    out = x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
    return out.reshape(b, cams, h, w, 3)
