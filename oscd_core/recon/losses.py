"""Image losses of 3DGS training: L1 and SSIM with an 11×11 Gaussian window (σ = 1.5) and
zero padding, as the 3DGS reference implementation (METHOD.md §1: 0.8·L1 + 0.2·(1 − SSIM)).
The project's image metrics (PSNR, the cues' SSIM map) are in `oscd_core.metrics`.
Images are H×W×C tensors in [0, 1].
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


@functools.lru_cache(maxsize=8)
def _window(size: int, sigma: float, channels: int, dtype: torch.dtype, device: str) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-x * x / (2 * sigma * sigma))
    g = (g / g.sum()).to(dtype)
    w = torch.outer(g, g)
    return w.expand(channels, 1, size, size).contiguous().to(device)


def ssim_map(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Per-pixel SSIM (H×W, averaged over channels) with zero padding at the borders,
    as the 3DGS reference implementation."""
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    C = x.shape[1]
    w = _window(window, sigma, C, x.dtype, str(x.device))
    pad = window // 2
    mu_x = F.conv2d(x, w, padding=pad, groups=C)
    mu_y = F.conv2d(y, w, padding=pad, groups=C)
    sxx = F.conv2d(x * x, w, padding=pad, groups=C) - mu_x * mu_x
    syy = F.conv2d(y * y, w, padding=pad, groups=C) - mu_y * mu_y
    sxy = F.conv2d(x * y, w, padding=pad, groups=C) - mu_x * mu_y
    s = ((2 * mu_x * mu_y + SSIM_C1) * (2 * sxy + SSIM_C2)) / (
        (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sxx + syy + SSIM_C2))
    return s[0].mean(0)


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return ssim_map(a, b).mean()


def l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).abs().mean()


def photometric_loss(render: torch.Tensor, target: torch.Tensor, lambda_dssim: float = 0.2) -> torch.Tensor:
    """(1 − λ)·L1 + λ·(1 − SSIM), the 3DGS training loss."""
    return (1 - lambda_dssim) * l1(render, target) + lambda_dssim * (1 - ssim(render, target))
