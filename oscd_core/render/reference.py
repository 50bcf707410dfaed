"""Brute-force per-pixel rasteriser: the oracle the fast backends are tested against.

Every Gaussian is evaluated at every pixel centre (dense H·W×N), sorted by depth, and
composited front to back with the exact 3DGS rules (α ≥ 1/255, α ≤ 0.99, stop before
T < 1e-4). Only for small images and few Gaussians.
"""

from __future__ import annotations

import torch

from ..camera import Camera
from ..gaussians import Gaussians
from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN, project


def rasterize_reference(gaussians: Gaussians, camera: Camera, sh_degree: int | None = None,
                        background: torch.Tensor | None = None, override_color=None):
    """Returns (color H×W×C, alpha H×W, depth H×W)."""
    proj = project(gaussians, camera, sh_degree, override_color)
    W, H = camera.width, camera.height
    dtype = proj.means2d.dtype
    order = torch.argsort(proj.depth.detach(), stable=True)
    order = order[proj.valid[order]]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    px = xs.reshape(-1, 1) + 0.5
    py = ys.reshape(-1, 1) + 0.5
    m = proj.means2d[order]
    a, b, c = proj.conic[order].unbind(-1)
    dx, dy = px - m[:, 0], py - m[:, 1]
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    alpha = (proj.opacity[order] * torch.exp(power)).clamp_max(ALPHA_MAX)
    alpha = torch.where((alpha >= ALPHA_MIN) & (power <= 0), alpha, torch.zeros_like(alpha))
    # Sequential front-to-back loop over Gaussians, vectorised over pixels.
    T = torch.ones(H * W, dtype=torch.float64)
    done = torch.zeros(H * W, dtype=torch.bool)
    col = proj.color[order]
    out_c = torch.zeros(H * W, col.shape[1], dtype=dtype)
    out_a = torch.zeros(H * W, dtype=dtype)
    out_d = torch.zeros(H * W, dtype=dtype)
    z = proj.depth[order]
    for k in range(len(order)):
        ak = alpha[:, k]
        test_T = T * (1 - ak.double())
        stop = test_T < T_MIN
        done = done | stop
        use = (~done) & (ak > 0)
        wk = torch.where(use, ak * T.to(dtype), torch.zeros_like(ak))
        out_c = out_c + wk[:, None] * col[k]
        out_a = out_a + wk
        out_d = out_d + wk * z[k]
        T = torch.where(use, test_T, T)
    if background is not None:
        out_c = out_c + (1 - out_a)[:, None] * background.to(dtype)
    return out_c.reshape(H, W, -1), out_a.reshape(H, W), out_d.reshape(H, W)
