"""Mask boundaries snapped to the edges of the frame and the render (`fusion.snap_radius`).

The cue maps are smooth (an 11×11 window for C_pix, C_feat at a quarter of the resolution,
upsampled), so a thresholded mask has its boundary a few pixels off the object's outline. The
guided filter (He, Sun and Tang, ECCV 2010) of the binary mask, with the frame and the render
stacked as a 6-channel guide, moves that boundary onto the nearest edge of either image: an added
object's outline is an edge of the frame, a removed one's an edge of the render. In each window
the filter fits the mask as an affine function of the guide's colours, so a window that straddles
an edge splits along it; the snapped mask is the filter's output above 0.5.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..io import to_uint8


def edge_guide(image: np.ndarray, render: np.ndarray) -> torch.Tensor:
    """The guide of one view: frame and render (H×W×3 floats in [0, 1]) as H·W·6 uint8."""
    g = np.concatenate([np.asarray(image, np.float32)[..., :3], np.asarray(render, np.float32)[..., :3]], -1)
    return torch.from_numpy(np.ascontiguousarray(to_uint8(g))).reshape(-1)


def _box(x: torch.Tensor, r: int) -> torch.Tensor:
    """Mean over the (2r+1)² window of every channel of a C×H×W tensor (borders replicated), by
    running sums in float64 (O(1) per pixel; float32 sums would cancel in the window variances)."""
    k = 2 * r + 1
    y = F.pad(x[None], (r, r, r, r), mode="replicate")[0].double()
    y = F.pad(y.cumsum(1), (0, 0, 1, 0))
    y = y[:, k:] - y[:, :-k]
    y = F.pad(y.cumsum(2), (1, 0))
    return ((y[:, :, k:] - y[:, :, :-k]) / (k * k)).to(x.dtype)


def guided_filter(guide: torch.Tensor, p: torch.Tensor, radius: int, eps: float, subsample: int = 1) -> torch.Tensor:
    """He et al.'s guided filter of `p` (H×W) with a C×H×W `guide` (C ≥ 1): q = ā·I + b̄ with
    a = (Σ_I + eps·Id)⁻¹ cov(I, p) and b = p̄ − a·Ī per (2·radius+1)² window. `subsample` s > 1:
    the fast guided filter (He and Sun 2015): a and b from the guide and p shrunk s times (radius
    / s), ā and b̄ enlarged back and applied to the full guide."""
    full = guide
    if subsample > 1:
        size = (max(1, guide.shape[1] // subsample), max(1, guide.shape[2] // subsample))
        guide = F.interpolate(guide[None], size=size, mode="area")[0]
        p = F.interpolate(p[None, None], size=size, mode="area")[0, 0]
        radius = max(1, round(radius / subsample))
    C, H, W = guide.shape
    mean_i = _box(guide, radius)
    mean_p = _box(p[None], radius)[0]
    cov_ip = _box(guide * p[None], radius) - mean_i * mean_p[None]
    # a window that holds only 0s or only 1s has cov(I, p) = 0, so a = 0 there: solve only the
    # windows that straddle the mask's boundary
    band = (cov_ip.abs().sum(0) > 0).reshape(-1)
    a = torch.zeros(C, H * W, dtype=guide.dtype)
    if bool(band.any()):
        rows, cols = torch.triu_indices(C, C)
        prod = (_box(guide[rows] * guide[cols], radius) - mean_i[rows] * mean_i[cols]).reshape(len(rows), -1)[:, band]
        sigma = torch.empty(int(band.sum()), C, C, dtype=guide.dtype)
        sigma[:, rows, cols] = prod.T
        sigma[:, cols, rows] = prod.T
        sigma = sigma + eps * torch.eye(C, dtype=guide.dtype)
        a[:, band] = torch.linalg.solve(sigma, cov_ip.reshape(C, -1)[:, band].T[..., None])[..., 0].T
    a = a.reshape(C, H, W)
    b = mean_p - (a * mean_i).sum(0)
    ab = _box(torch.cat([a, b[None]]), radius)
    if subsample > 1:
        ab = F.interpolate(ab[None], size=full.shape[1:], mode="bilinear", align_corners=False)[0]
    return (ab[:C] * full).sum(0) + ab[C]


def snap_mask(mask: np.ndarray, guide: torch.Tensor, radius: int, eps: float,
              subsample: int | None = None) -> np.ndarray:
    """`mask` (H×W bool) with its boundary snapped to the edges of `guide` (`edge_guide`, H·W·6
    uint8); `subsample` of the fast filter, by default radius // 3 (at least 1). Only the mask's
    bounding box, grown by what the two windows, the shrinking and the enlarging reach
    (2·radius + 3·subsample + 2 px), is filtered: the filter is 0 at every pixel outside it, so
    without subsampling the result is the whole frame's exactly."""
    if radius <= 0 or not mask.any():
        return mask
    subsample = max(1, radius // 3) if subsample is None else subsample
    H, W = mask.shape
    ys, xs = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    m = 2 * radius + 3 * subsample + 2
    y0, y1 = max(0, ys[0] - m), min(H, ys[-1] + m + 1)
    x0, x1 = max(0, xs[0] - m), min(W, xs[-1] + m + 1)
    g = guide.reshape(H, W, -1)[y0:y1, x0:x1].permute(2, 0, 1).float() / 255.0
    p = torch.from_numpy(np.ascontiguousarray(mask[y0:y1, x0:x1])).float()
    out = np.zeros_like(mask)
    out[y0:y1, x0:x1] = (guided_filter(g, p, radius, eps, subsample) > 0.5).numpy()
    return out
