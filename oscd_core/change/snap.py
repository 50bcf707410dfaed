"""Mask boundaries snapped to the edges of the frame and the render (`fusion.snap_radius`).

The cue maps are smooth (an 11×11 window for C_pix, C_feat at a quarter of the resolution,
upsampled), so a thresholded mask has its boundary a few pixels off the object's outline. The
guided filter (He, Sun and Tang, ECCV 2010) of the binary mask, with the frame and the render
stacked as a 6-channel guide, moves that boundary onto the nearest edge of either image: an added
object's outline is an edge of the frame, a removed one's an edge of the render. In each window
the filter fits the mask as an affine function of the guide's colours, so a window that straddles
an edge splits along it; the snapped mask is the filter's output above 0.5. `guided_filter` is the
filter in torch (the reference); `snap_mask` runs its compiled form (`fast_guided_filter`, float64
throughout): 5.8 against 12 ms for a 320×240 crop with six channels at radius 6, shrunk twice.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..io import to_uint8

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency
    njit = None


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


def _shrunk_radius(radius: int, subsample: int) -> int:
    """The window radius on the guide shrunk `subsample` times (the fast guided filter)."""
    return max(1, round(radius / subsample))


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
        radius = _shrunk_radius(radius, subsample)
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


if njit is not None:
    @njit(cache=True, nogil=True, error_model="numpy")
    def _box2d(x, y, r, out):
        """out = the mean of x·y (H×W float64 each) over (2r+1)² windows, borders replicated."""
        H, W = x.shape
        k = 2 * r + 1
        rows = np.empty((H, W))
        pre = np.empty(W + 2 * r + 1)
        for i in range(H):                                   # along rows
            pre[0] = 0.0
            for j in range(W + 2 * r):
                jj = min(max(j - r, 0), W - 1)
                pre[j + 1] = pre[j] + x[i, jj] * y[i, jj]
            for j in range(W):
                rows[i, j] = pre[j + k] - pre[j]
        cols = np.empty((H + 2 * r + 1, W))                 # along columns: prefix sums of whole rows
        cols[0] = 0.0
        for i in range(H + 2 * r):
            src = min(max(i - r, 0), H - 1)
            for j in range(W):
                cols[i + 1, j] = cols[i, j] + rows[src, j]
        for i in range(H):
            for j in range(W):
                out[i, j] = (cols[i + k, j] - cols[i, j]) / (k * k)

    @njit(cache=True, nogil=True, error_model="numpy")
    def _area(x, oh, ow):
        """Area (adaptive average) resampling of x (C×H×W) to C×oh×ow, torch's cell bounds."""
        C, H, W = x.shape
        out = np.zeros((C, oh, ow))
        for c in range(C):
            for i in range(oh):
                y0, y1 = (i * H) // oh, -((-(i + 1) * H) // oh)
                for j in range(ow):
                    x0, x1 = (j * W) // ow, -((-(j + 1) * W) // ow)
                    acc = 0.0
                    for y in range(y0, y1):
                        for xx in range(x0, x1):
                            acc += x[c, y, xx]
                    out[c, i, j] = acc / ((y1 - y0) * (x1 - x0))
        return out

    @njit(cache=True, nogil=True, error_model="numpy")
    def _fast_guided(full, p_full, radius, eps, s):
        """`guided_filter(full, p_full, …, subsample=s)` in float64; `radius` already divided by s."""
        C, H, W = full.shape
        if s > 1:
            oh, ow = max(1, H // s), max(1, W // s)
            guide = _area(full, oh, ow)
            p = _area(p_full.reshape(1, H, W), oh, ow)[0]
        else:
            oh, ow = H, W
            guide, p = full, p_full
        r = radius
        one = np.ones((oh, ow))
        mean_i = np.empty((C, oh, ow))
        cov_ip = np.empty((C, oh, ow))
        mean_p = np.empty((oh, ow))
        _box2d(p, one, r, mean_p)
        for c in range(C):
            _box2d(guide[c], one, r, mean_i[c])
            _box2d(guide[c], p, r, cov_ip[c])
        band = np.zeros((oh, ow), np.bool_)
        for y in range(oh):
            for x in range(ow):
                t = 0.0
                for c in range(C):
                    cov_ip[c, y, x] -= mean_i[c, y, x] * mean_p[y, x]
                    t += abs(cov_ip[c, y, x])
                band[y, x] = t > 0
        sig = np.empty((C, C, oh, ow))                       # the upper triangle is used
        for c in range(C):
            for e in range(c, C):
                _box2d(guide[c], guide[e], r, sig[c, e])
                for y in range(oh):
                    for x in range(ow):
                        sig[c, e, y, x] -= mean_i[c, y, x] * mean_i[e, y, x]
        ab = np.zeros((C + 1, oh, ow))
        L = np.empty((C, C))
        z = np.empty(C)
        for y in range(oh):
            for x in range(ow):
                if band[y, x]:                               # (Σ + eps·Id) a = cov(I, p) by Cholesky
                    for c in range(C):
                        for e in range(c + 1):
                            v = sig[e, c, y, x] + (eps if e == c else 0.0)
                            for f in range(e):
                                v -= L[c, f] * L[e, f]
                            L[c, e] = np.sqrt(v) if e == c else v / L[e, e]
                    for c in range(C):
                        v = cov_ip[c, y, x]
                        for f in range(c):
                            v -= L[c, f] * z[f]
                        z[c] = v / L[c, c]
                    for c in range(C - 1, -1, -1):
                        v = z[c]
                        for f in range(c + 1, C):
                            v -= L[f, c] * ab[f, y, x]
                        ab[c, y, x] = v / L[c, c]
                b = mean_p[y, x]
                for c in range(C):
                    b -= ab[c, y, x] * mean_i[c, y, x]
                ab[C, y, x] = b
        for c in range(C + 1):
            _box2d(ab[c].copy(), one, r, ab[c])
        xa, xb, wxs = np.empty(W, np.int64), np.empty(W, np.int64), np.empty(W)
        for x in range(W):                                   # bilinear (align_corners False) onto the full guide
            sx = max((x + 0.5) * ow / W - 0.5, 0.0) if s > 1 else float(x)
            xa[x] = int(sx)
            xb[x], wxs[x] = min(xa[x] + 1, ow - 1), sx - xa[x]
        out = np.zeros((H, W))
        row = np.empty(ow)
        for y in range(H):
            sy = max((y + 0.5) * oh / H - 0.5, 0.0) if s > 1 else float(y)
            y0 = int(sy)
            y1, wy = min(y0 + 1, oh - 1), sy - y0
            for c in range(C + 1):
                for j in range(ow):
                    row[j] = (1 - wy) * ab[c, y0, j] + wy * ab[c, y1, j]
                for x in range(W):
                    v = (1 - wxs[x]) * row[xa[x]] + wxs[x] * row[xb[x]]
                    out[y, x] += v * (full[c, y, x] if c < C else 1.0)
        return out
else:  # pragma: no cover
    _fast_guided = None


def fast_guided_filter(guide: np.ndarray, p: np.ndarray, radius: int, eps: float, subsample: int = 1) -> np.ndarray:
    """`guided_filter` compiled, in float64: `guide` C×H×W, `p` H×W (numpy)."""
    radius = _shrunk_radius(radius, subsample) if subsample > 1 else radius
    return _fast_guided(np.ascontiguousarray(guide, np.float64), np.ascontiguousarray(p, np.float64),
                        int(radius), float(eps), int(subsample))


def snap_mask(mask: np.ndarray, guide: torch.Tensor, radius: int, eps: float,
              subsample: int | None = None, compiled: bool = True) -> np.ndarray:
    """`mask` (H×W bool) with its boundary snapped to the edges of `guide` (`edge_guide`, H·W·6
    uint8); `subsample` of the fast filter, by default radius // 3 (at least 1). Only the mask's
    bounding box, grown by what the two windows, the shrinking and the enlarging reach
    (2·radius + 3·subsample + 2 px), is filtered: the filter is 0 at every pixel outside it, so
    without subsampling the result is the whole frame's exactly. `compiled`: the compiled filter
    (`fast_guided_filter`), else the torch one."""
    if radius <= 0 or not mask.any():
        return mask
    subsample = max(1, radius // 3) if subsample is None else subsample
    H, W = mask.shape
    ys, xs = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    m = 2 * radius + 3 * subsample + 2
    y0, y1 = max(0, ys[0] - m), min(H, ys[-1] + m + 1)
    x0, x1 = max(0, xs[0] - m), min(W, xs[-1] + m + 1)
    g = guide.reshape(H, W, -1)[y0:y1, x0:x1].permute(2, 0, 1)
    crop = np.ascontiguousarray(mask[y0:y1, x0:x1])
    out = np.zeros_like(mask)
    if compiled and _fast_guided is not None:
        q = fast_guided_filter(g.numpy() / 255.0, crop, radius, eps, subsample)
    else:
        q = guided_filter(g.float() / 255.0, torch.from_numpy(crop).float(), radius, eps, subsample).numpy()
    out[y0:y1, x0:x1] = q > 0.5
    return out
