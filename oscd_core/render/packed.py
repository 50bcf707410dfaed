"""The `torch` backend: packed (pixel, Gaussian) pairs with segmented compositing.

ARCHITECTURE.md, "Rasteriser backends". Instead of tiles with padded per-tile lists,
enumerate only the pairs whose alpha reaches 1/255, order them by pixel then depth,
and composite every pixel's run with a segmented cumulative sum of log(1 − α) in
float64. Compositing stops exactly where 3DGS stops (before transmittance falls below
1e-4). Differentiable by autograd in every Gaussian parameter; runs on CPU and CUDA.
"""

from __future__ import annotations

import torch

from ..camera import Camera
from ..gaussians import Gaussians
from .projection import ALPHA_MIN, LOG_T_MIN, Projected, gaussian_alpha, pixel_extent, project, screen_radius
from .types import BlendWeights, RenderOutput

# Candidate pairs are enumerated in chunks of Gaussians so that memory stays bounded.
MAX_CANDIDATES_PER_CHUNK = 8_000_000


def _candidate_pairs(proj: Projected, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(gaussian, pixel) pairs with alpha ≥ 1/255, Gaussians in front-to-back order (no grad)."""
    device = proj.means2d.device
    with torch.no_grad():
        ex, ey = pixel_extent(proj)
        mx, my = proj.means2d[:, 0], proj.means2d[:, 1]
        x0 = torch.ceil(mx - ex - 0.5).clamp_min(0)
        x1 = torch.floor(mx + ex - 0.5).clamp_max(width - 1)
        y0 = torch.ceil(my - ey - 0.5).clamp_min(0)
        y1 = torch.floor(my + ey - 0.5).clamp_max(height - 1)
        finite = torch.isfinite(x0) & torch.isfinite(x1) & torch.isfinite(y0) & torch.isfinite(y1)
        ok = proj.valid & finite & (x1 >= x0) & (y1 >= y0)
        order = torch.nonzero(ok).squeeze(1)
        order = order[torch.argsort(proj.depth[order].detach(), stable=True)]
        bw = (x1 - x0 + 1)[order].long()
        bh = (y1 - y0 + 1)[order].long()
        counts = bw * bh
        bx0, by0 = x0[order].long(), y0[order].long()
        g_out, p_out = [], []
        csum = torch.cumsum(counts, 0)
        start = 0
        while start < len(order):
            base = int(csum[start - 1]) if start else 0
            end = int(torch.searchsorted(csum, base + MAX_CANDIDATES_PER_CHUNK, right=True))
            end = max(end, start + 1)
            sl = slice(start, end)
            cnt = counts[sl]
            local = torch.repeat_interleave(torch.arange(end - start, device=device), cnt)
            first = torch.cumsum(cnt, 0) - cnt
            off = torch.arange(int(cnt.sum()), device=device) - first[local]
            w = bw[sl][local]
            px = bx0[sl][local] + off % w
            py = by0[sl][local] + off // w
            g = order[sl][local]
            alpha, power = gaussian_alpha(proj, g, px, py)
            keep = (alpha >= ALPHA_MIN) & (power <= 0)
            g_out.append(g[keep])
            p_out.append((py * width + px)[keep])
            start = end
        if not g_out:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, empty
        g = torch.cat(g_out)
        pix = torch.cat(p_out)
        # Stable sort by pixel keeps the front-to-back order inside every pixel.
        pix, perm = torch.sort(pix, stable=True)
        return g[perm], pix


def _segments(pix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Segment id of every pair and the index of each segment's first pair."""
    start = torch.ones_like(pix, dtype=torch.bool)
    start[1:] = pix[1:] != pix[:-1]
    seg = torch.cumsum(start, 0) - 1
    return seg, torch.nonzero(start).squeeze(1)


def _log_transmittance(alpha: torch.Tensor, seg: torch.Tensor, first: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exclusive log-transmittance of every pair in its pixel (float64) and log(1 − α)."""
    l1m = torch.log1p(-alpha.double())
    excl = torch.cumsum(l1m, 0) - l1m
    return excl - excl[first][seg], l1m


def _composited_pairs(proj: Projected, width: int, height: int):
    """Pairs that 3DGS composites (early termination applied), with grad-carrying weights."""
    g, pix = _candidate_pairs(proj, width, height)
    if len(g):
        with torch.no_grad():
            seg, first = _segments(pix)
            a0, _ = gaussian_alpha(proj, g, pix % width, pix // width)
            logT, l1m = _log_transmittance(a0, seg, first)
            keep = (logT + l1m) >= LOG_T_MIN
        g, pix = g[keep], pix[keep]
    seg, first = _segments(pix)
    alpha, _ = gaussian_alpha(proj, g, pix % width, pix // width)
    logT, _ = _log_transmittance(alpha, seg, first)
    weight = alpha * torch.exp(logT).to(alpha.dtype)
    return g, pix, weight


def rasterize_packed(gaussians: Gaussians, camera: Camera, sh_degree: int | None = None,
                     background: torch.Tensor | None = None, override_color: torch.Tensor | None = None,
                     near: float = 0.01) -> RenderOutput:
    proj = project(gaussians, camera, sh_degree, override_color, near)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    W, H = camera.width, camera.height
    g, pix, w = _composited_pairs(proj, W, H)
    col = proj.color
    C = col.shape[1]
    dtype, device = col.dtype, col.device
    color = torch.zeros(H * W, C, dtype=dtype, device=device).index_add(0, pix, w[:, None] * col[g])
    alpha = torch.zeros(H * W, dtype=dtype, device=device).index_add(0, pix, w)
    depth = torch.zeros(H * W, dtype=dtype, device=device).index_add(0, pix, w * proj.depth[g])
    if background is not None:
        color = color + (1.0 - alpha)[:, None] * background.to(dtype).to(device)
    radii = torch.zeros(len(gaussians), dtype=torch.int32, device=device)
    visible = torch.zeros(len(gaussians), dtype=torch.bool, device=device)
    if len(g):
        visible[g] = True
        radii[visible] = screen_radius(proj)[visible].to(torch.int32)
    return RenderOutput(color.reshape(H, W, C), alpha.reshape(H, W), depth.reshape(H, W),
                        radii, visible, means2d, int(len(g)))


def blend_weights_packed(gaussians: Gaussians, camera: Camera, min_weight: float = 0.0,
                         near: float = 0.01) -> BlendWeights:
    """Sparse (pixel, Gaussian, wᵢ = Tᵢ αᵢ) triples of one view, sorted by pixel then depth."""
    with torch.no_grad():
        proj = project(gaussians, camera, 0, torch.zeros(len(gaussians), 1, dtype=gaussians.means.dtype,
                                                         device=gaussians.device), near)
        g, pix, w = _composited_pairs(proj, camera.width, camera.height)
        if min_weight > 0:
            keep = w >= min_weight
            g, pix, w = g[keep], pix[keep], w[keep]
    return BlendWeights(pix, g, w.float(), camera.height, camera.width, len(gaussians))
