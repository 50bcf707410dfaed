"""The `torch` backend: packed (pixel, Gaussian) pairs with segmented compositing.

ARCHITECTURE.md, "Rasteriser backends". Instead of tiles with padded per-tile lists,
enumerate only the pairs whose alpha reaches 1/255, order them by pixel then depth,
and composite every pixel's run with a segmented cumulative sum of log(1 − α) in
float64. Compositing stops exactly where 3DGS stops (before transmittance falls below
1e-4). The compositing step is one autograd Function with a hand-written backward
(the 3DGS gradients, expressed with segmented suffix sums), so no per-pair graph is
kept; projection and SH stay under autograd. Runs on CPU and CUDA.
"""

from __future__ import annotations

import torch

from ..camera import Camera
from ..gaussians import Gaussians
from .projection import ALPHA_MAX, ALPHA_MIN, LOG_T_MIN, Projected, pixel_boxes, project, screen_radius
from .types import BlendWeights, RenderOutput

# Candidate pairs are enumerated in chunks of Gaussians so that memory stays bounded.
MAX_CANDIDATES_PER_CHUNK = 8_000_000


def _pair_alpha(geom: torch.Tensor, pix: torch.Tensor, width: int):
    """Per-pair (dx, dy, Gaussian falloff G, raw alpha o·G) from gathered geometry rows.

    geom: P×6 rows (mx, my, a, b, c, opacity) of the pairs' Gaussians."""
    px = (pix % width).to(geom.dtype) + 0.5
    py = torch.div(pix, width, rounding_mode="floor").to(geom.dtype) + 0.5
    dx = px - geom[:, 0]
    dy = py - geom[:, 1]
    power = -0.5 * (geom[:, 2] * dx * dx + geom[:, 4] * dy * dy) - geom[:, 3] * dx * dy
    G = torch.exp(power)
    return dx, dy, G, geom[:, 5] * G, power


def _geometry(proj: Projected) -> torch.Tensor:
    return torch.cat([proj.means2d, proj.conic, proj.opacity[:, None]], 1)


def _candidate_pairs(proj: Projected, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(gaussian, pixel) pairs with alpha ≥ 1/255, sorted by pixel then depth (no grad)."""
    device = proj.means2d.device
    with torch.no_grad():
        x0, x1, y0, y1, ok = pixel_boxes(proj, width, height)
        order = torch.nonzero(ok).squeeze(1)
        order = order[torch.argsort(proj.depth[order].detach(), stable=True)]
        geom = _geometry(proj).detach()
        bw = (x1 - x0 + 1)[order].long()
        bh = (y1 - y0 + 1)[order].long()
        counts = bw * bh
        base_pix = y0[order].long() * width + x0[order].long()
        g_out, p_out = [], []
        csum = torch.cumsum(counts, 0)
        start = 0
        while start < len(order):
            base = int(csum[start - 1]) if start else 0
            end = int(torch.searchsorted(csum, base + MAX_CANDIDATES_PER_CHUNK, right=True))
            end = max(end, start + 1)
            cnt = counts[start:end]
            local = torch.repeat_interleave(torch.arange(end - start, device=device), cnt)
            off = torch.arange(int(cnt.sum()), device=device) - (torch.cumsum(cnt, 0) - cnt).index_select(0, local)
            w = bw[start:end].index_select(0, local)
            q = torch.div(off, w, rounding_mode="floor")
            pix = base_pix[start:end].index_select(0, local) + q * width + (off - q * w)
            g = order[start:end].index_select(0, local)
            _, _, _, alpha, power = _pair_alpha(geom.index_select(0, g), pix, width)
            keep = torch.nonzero((alpha >= ALPHA_MIN) & (power <= 0)).squeeze(1)
            g_out.append(g.index_select(0, keep))
            p_out.append(pix.index_select(0, keep))
            start = end
        if not g_out:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, empty
        g = torch.cat(g_out)
        pix = torch.cat(p_out)
        # A stable sort by pixel keeps the front-to-back order inside every pixel.
        pix, perm = torch.sort(pix.int() if width * height < 2 ** 31 else pix, stable=True)
        return g.index_select(0, perm), pix.long()


def _segments(pix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Segment id of every pair, and the first and last pair index of every segment."""
    start = torch.ones_like(pix, dtype=torch.bool)
    start[1:] = pix[1:] != pix[:-1]
    seg = torch.cumsum(start, 0) - 1
    first = torch.nonzero(start).squeeze(1)
    last = torch.cat([first[1:] - 1, first.new_tensor([len(pix) - 1])]) if len(pix) else first
    return seg, first, last


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of sorted pairs; hand-written 3DGS backward."""

    @staticmethod
    def forward(ctx, means2d, conic, opacity, color, depth, g, pix, width, height):
        geom = torch.cat([means2d, conic, opacity[:, None]], 1)
        pg = geom.index_select(0, g)
        dx, dy, G, araw, _ = _pair_alpha(pg, pix, width)
        alpha = araw.clamp_max(ALPHA_MAX)
        seg, first, _ = _segments(pix)
        l1m = torch.log1p(-alpha.double())
        excl = torch.cumsum(l1m, 0) - l1m
        logT = excl - excl.index_select(0, first).index_select(0, seg)
        keep = torch.nonzero((logT + l1m) >= LOG_T_MIN).squeeze(1)  # a prefix of every pixel's run
        g, pix, pg, dx, dy, G, araw, alpha = (x.index_select(0, keep) for x in (g, pix, pg, dx, dy, G, araw, alpha))
        T = torch.exp(logT.index_select(0, keep)).to(alpha.dtype)
        w = alpha * T
        col_g = color.index_select(0, g)
        z_g = depth.index_select(0, g)
        C = color.shape[1]
        src = torch.cat([w[:, None] * col_g, w[:, None], (w * z_g)[:, None]], 1)
        out = torch.zeros(width * height, C + 2, dtype=color.dtype, device=color.device).index_add_(0, pix, src)
        ctx.save_for_backward(g, pix, pg, dx, dy, G, araw, alpha, T, w, col_g, z_g)
        ctx.n = means2d.shape[0]
        ctx.mark_non_differentiable(g, pix)
        return out[:, :C], out[:, C], out[:, C + 1], g, pix, w

    @staticmethod
    def backward(ctx, gC, gA, gD, _g, _pix, gW):
        g, pix, pg, dx, dy, G, araw, alpha, T, w, col_g, z_g = ctx.saved_tensors
        C = col_g.shape[1]
        gp = torch.cat([gC, gA[:, None], gD[:, None]], 1).index_select(0, pix)
        v = (gp[:, :C] * col_g).sum(1) + gp[:, C] + gp[:, C + 1] * z_g
        if gW is not None:
            # A caller that uses the weights directly: d wᵢ adds to the value term.
            v = v + gW
        # Suffix sums S_i = Σ_{j>i, same pixel} w_j v_j, in float64.
        wv = (w * v).double()
        cs = torch.cumsum(wv, 0)
        seg, _, last = _segments(pix)
        S = (cs.index_select(0, last).index_select(0, seg) - cs).to(w.dtype)
        d_alpha = T * v - S / (1 - alpha)
        d_raw = torch.where(araw > ALPHA_MAX, torch.zeros_like(d_alpha), d_alpha)
        d_power = d_raw * araw
        a, b, c = pg[:, 2], pg[:, 3], pg[:, 4]
        grads = torch.cat([
            (d_power * (a * dx + b * dy))[:, None],
            (d_power * (b * dx + c * dy))[:, None],
            (d_power * (-0.5) * dx * dx)[:, None],
            (d_power * (-dx * dy))[:, None],
            (d_power * (-0.5) * dy * dy)[:, None],
            (d_raw * G)[:, None],
            w[:, None] * gp[:, :C],
            (w * gp[:, C + 1])[:, None],
        ], 1)
        acc = torch.zeros(ctx.n, grads.shape[1], dtype=grads.dtype, device=grads.device).index_add_(0, g, grads)
        return acc[:, 0:2], acc[:, 2:5], acc[:, 5], acc[:, 6:6 + C], acc[:, 6 + C], None, None, None, None


def _composite(proj: Projected, width: int, height: int):
    g, pix = _candidate_pairs(proj, width, height)
    return _Composite.apply(proj.means2d, proj.conic, proj.opacity, proj.color, proj.depth, g, pix, width, height)


def rasterize_packed(gaussians: Gaussians, camera: Camera, sh_degree: int | None = None,
                     background: torch.Tensor | None = None, override_color: torch.Tensor | None = None,
                     near: float = 0.01) -> RenderOutput:
    proj = project(gaussians, camera, sh_degree, override_color, near)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    W, H = camera.width, camera.height
    color, alpha, depth, g, _, _ = _composite(proj, W, H)
    if background is not None:
        color = color + (1.0 - alpha)[:, None] * background.to(color)
    device = means2d.device
    radii = torch.zeros(len(gaussians), dtype=torch.int32, device=device)
    visible = torch.zeros(len(gaussians), dtype=torch.bool, device=device)
    if len(g):
        visible[g] = True
        radii[visible] = screen_radius(proj)[visible].to(torch.int32)
    C = color.shape[1]
    return RenderOutput(color.reshape(H, W, C), alpha.reshape(H, W), depth.reshape(H, W),
                        radii, visible, means2d, int(len(g)))


def blend_weights_packed(gaussians: Gaussians, camera: Camera, min_weight: float = 0.0,
                         near: float = 0.01) -> BlendWeights:
    """Sparse (pixel, Gaussian, wᵢ = Tᵢ αᵢ) triples of one view, sorted by pixel then depth."""
    with torch.no_grad():
        zeros = torch.zeros(len(gaussians), 1, dtype=gaussians.means.dtype, device=gaussians.device)
        proj = project(gaussians, camera, 0, zeros, near)
        _, _, _, g, pix, w = _composite(proj, camera.width, camera.height)
        if min_weight > 0:
            keep = w >= min_weight
            g, pix, w = g[keep], pix[keep], w[keep]
    return BlendWeights(pix, g, w.float(), camera.height, camera.width, len(gaussians))
