"""The `numba` backend: the 3DGS tile rasteriser compiled for the CPU, forward and backward.

On CPU the vectorised `torch` backend spends most of its time enumerating and sorting
candidate (pixel, Gaussian) pairs. This backend does what the 3DGS CUDA kernels do,
compiled with numba: Gaussians sorted once by depth are binned into 16×16 tiles, then
every tile (in parallel) visits its Gaussians front to back, each only over the pixels
of its box, with the same alpha rule (α = min(0.99, o·G) ≥ 1/255) and the same exact
termination (stop before T·(1 − α) < 1e-4) as the other backends. The backward walks
each tile back to front from the final transmittance (the 3DGS gradients; per list
entry, then reduced serially, so no atomics and a deterministic result). Projection and
SH stay in torch under autograd.
For the online loop (METHOD.md §4) the same forward pass also emits the blending weights
as CSR arrays of W_view (pixels × Gaussians, pixel then depth order) through per-tile
buffers, and `csr_transpose` builds Wᵀ by a counting sort; its frozen geometry (no autograd)
is projected by a compiled pass too (`project_frozen`, the torch projection's float32 bits). The
depth order is a radix sort of the depths' float32 bits (the stable sort's permutation). The
kernels called from Python release the GIL (`nogil`), so a render overlaps other threads' work
(the pipelined online loop). numba's work-queue threading layer aborts the process when two
threads launch parallel kernels at once, so a render on one intra-op thread runs serial twins of
them (the same code compiled without `parallel`), which any number of threads may run at once;
a render on more threads launches its parallel kernels one at a time (`_launch`). Tested
against the `torch` backend, the brute-force oracle and float64 finite differences.
"""

from __future__ import annotations

import threading
import types

import numpy as np
import torch

from ..camera import Camera
from ..gaussians import Gaussians
from .projection import (ALPHA_MAX, ALPHA_MIN, DILATION, T_MIN, Projected, jacobian_limits, pixel_boxes, project,
                         screen_radius)
from .types import BlendWeights, RenderOutput

TILE = 16

try:
    import os

    import numba
    from numba import njit, prange

    # numba's OpenMP layer keeps its idle workers spinning, which steals a core from torch
    # and from other processes on a small machine; the work-queue layer does not spin.
    if "NUMBA_THREADING_LAYER" not in os.environ:
        numba.config.THREADING_LAYER = "workqueue"
except ImportError:   # pragma: no cover - numba is a dependency; keep the import error readable
    numba = None


def numba_available() -> bool:
    return numba is not None


def numba_threads() -> int | None:
    """numba's thread count in the calling thread (None without numba)."""
    return numba.get_num_threads() if numba is not None else None


if numba is not None:

    @njit(cache=True, nogil=True)
    def _bin_tiles(order, x0, x1, y0, y1, tiles_x, tiles_y):
        """Tile lists: for every tile the Gaussians (in `order`, i.e. front to back) whose
        pixel box touches it. Returns (start offsets T+1, Gaussian indices, and offsets T+1
        of a per-tile pair buffer large enough for every (pixel, Gaussian) box pair)."""
        n_t = tiles_x * tiles_y
        counts = np.zeros(n_t + 1, np.int64)
        for k in range(order.shape[0]):
            g = order[k]
            for ty in range(y0[g] // TILE, y1[g] // TILE + 1):
                for tx in range(x0[g] // TILE, x1[g] // TILE + 1):
                    counts[ty * tiles_x + tx + 1] += 1
        for t in range(n_t):
            counts[t + 1] += counts[t]
        lists = np.empty(counts[n_t], np.int32)
        cursor = counts[:-1].copy()
        cap = np.zeros(n_t + 1, np.int64)
        for k in range(order.shape[0]):
            g = order[k]
            for ty in range(y0[g] // TILE, y1[g] // TILE + 1):
                hy = min(y1[g], ty * TILE + TILE - 1) - max(y0[g], ty * TILE) + 1
                for tx in range(x0[g] // TILE, x1[g] // TILE + 1):
                    t = ty * tiles_x + tx
                    lists[cursor[t]] = g
                    cursor[t] += 1
                    cap[t + 1] += hy * (min(x1[g], tx * TILE + TILE - 1) - max(x0[g], tx * TILE) + 1)
        for t in range(n_t):
            cap[t + 1] = cap[t] + min(cap[t + 1], TILE * TILE * (counts[t + 1] - counts[t]))
        return counts, lists, cap

    @njit(cache=True, inline="always")
    def _row_times(a0, a1, a2, M):
        """The row vector (a0, a1, a2) times the 3×3 matrix M, each entry summed left to right
        (as torch's small matmul)."""
        return (a0 * M[0, 0] + a1 * M[1, 0] + a2 * M[2, 0], a0 * M[0, 1] + a1 * M[1, 1] + a2 * M[2, 1],
                a0 * M[0, 2] + a1 * M[1, 2] + a2 * M[2, 2])

    @njit(cache=True, nogil=True)
    def _project_frozen(means, cov3d, opacity, R, t, f, c, lim, near, width, height, alpha_min, dilation,
                        means2d, depth, conic, cov2d, valid, boxes):
        """`projection.project` and `projection.pixel_boxes` without autograd, in one pass over
        the Gaussians: torch's float32 operations in torch's order (its small matmuls sum left
        to right), so the same bits. Writes the 2D means, depths, conics, 2D covariances,
        `valid` and the integer pixel boxes (x0, x1, y0, y1; zero where not `ok`); returns `ok`."""
        n = means.shape[0]
        ok = np.zeros(n, np.bool_)
        one, half, two, zero = np.float32(1.0), np.float32(0.5), np.float32(2.0), np.float32(0.0)
        for i in range(n):
            m0, m1, m2 = means[i, 0], means[i, 1], means[i, 2]
            x = m0 * R[0, 0] + m1 * R[0, 1] + m2 * R[0, 2] + t[0]
            y = m0 * R[1, 0] + m1 * R[1, 1] + m2 * R[1, 2] + t[1]
            z = m0 * R[2, 0] + m1 * R[2, 1] + m2 * R[2, 2] + t[2]
            v = z > near
            zs = z if v else one
            mx = f[0] * x / zs + c[0]
            my = f[1] * y / zs + c[1]
            means2d[i, 0] = mx
            means2d[i, 1] = my
            depth[i] = z
            xc = min(max(x / zs, -lim[0]), lim[0]) * zs
            yc = min(max(y / zs, -lim[1]), lim[1]) * zs
            zz = zs * zs
            inv = one / zs                   # torch computes fx / zs as reciprocal(zs) · fx
            j00, j02 = inv * f[0], -f[0] * xc / zz
            j11, j12 = inv * f[1], -f[1] * yc / zz
            # T = J·R (2×3; J's zeros take part in the sums, as in the matmul), A = T·Σ, cov = A·Tᵀ
            t00, t01, t02 = _row_times(j00, zero, j02, R)
            t10, t11, t12 = _row_times(zero, j11, j12, R)
            S = cov3d[i]
            a00, a01, a02 = _row_times(t00, t01, t02, S)
            a10, a11, a12 = _row_times(t10, t11, t12, S)
            cxx = a00 * t00 + a01 * t01 + a02 * t02 + dilation
            cxy = a00 * t10 + a01 * t11 + a02 * t12
            cyy = a10 * t10 + a11 * t11 + a12 * t12 + dilation
            det = cxx * cyy - cxy * cxy
            v = v and det > zero
            det_s = det if v else one
            conic[i, 0] = cyy / det_s
            conic[i, 1] = -cxy / det_s
            conic[i, 2] = cxx / det_s
            cov2d[i, 0] = cxx
            cov2d[i, 1] = cxy
            cov2d[i, 2] = cyy
            o = opacity[i]
            v = v and o >= alpha_min
            valid[i] = v
            r2 = two * np.log(max(o, alpha_min) / alpha_min)
            ex = np.sqrt(r2 * max(cxx, zero))
            ey = np.sqrt(r2 * max(cyy, zero))
            x0 = max(np.ceil(mx - ex - half), zero)
            x1 = min(np.floor(mx + ex - half), np.float32(width - 1))
            y0 = max(np.ceil(my - ey - half), zero)
            y1 = min(np.floor(my + ey - half), np.float32(height - 1))
            good = v and np.isfinite(x0) and np.isfinite(x1) and np.isfinite(y0) and np.isfinite(y1) \
                and x1 >= x0 and y1 >= y0
            ok[i] = good
            if good:
                boxes[0, i], boxes[1, i], boxes[2, i], boxes[3, i] = int(x0), int(x1), int(y0), int(y1)
            else:
                boxes[0, i], boxes[1, i], boxes[2, i], boxes[3, i] = 0, 0, 0, 0
        return ok

    @njit(cache=True, nogil=True)
    def _depth_order(keys, idx):
        """`idx` stably sorted by `keys` (the uint32 bits of positive float32 depths, which
        sort as the depths do): a three-pass LSD radix sort (11-bit digits), the same
        permutation as a stable comparison sort, in linear time."""
        n = idx.shape[0]
        src_k, src_i = keys.copy(), idx.copy()
        dst_k, dst_i = np.empty_like(src_k), np.empty_like(src_i)
        for shift in (0, 11, 22):
            start = np.zeros(2049, np.int64)
            for q in range(n):
                start[((src_k[q] >> shift) & 2047) + 1] += 1
            for b in range(2048):
                start[b + 1] += start[b]
            for q in range(n):
                b = (src_k[q] >> shift) & 2047
                z = start[b]
                dst_k[z] = src_k[q]
                dst_i[z] = src_i[q]
                start[b] = z + 1
            src_k, dst_k = dst_k, src_k
            src_i, dst_i = dst_i, src_i
        return src_i

    @njit(cache=True, inline="always")
    def _tile_rect(t, tiles_x, width, height):
        """Origin (x, y) and size (w, h) of tile t."""
        tx0 = (t % tiles_x) * TILE
        ty0 = (t // tiles_x) * TILE
        return tx0, ty0, min(TILE, width - tx0), min(TILE, height - ty0)

    @njit(cache=True, inline="always")
    def _span_terms(a, b, c, op, k1, x0g, x1g, tx0, tw):
        """Per-Gaussian setup of `_row_span` in one tile: (skip, usable, 2·ln(op/k1), b² − ac,
        1/a, first and last column of the box in the tile). `skip` when op < k1: alpha ≤ op
        stays below 1/255 at every pixel."""
        xa, xb = max(x0g, tx0), min(x1g, tx0 + tw - 1)
        if op < k1:
            return True, False, 0.0, 0.0, 0.0, xa, xb
        a, b, c = np.float64(a), np.float64(b), np.float64(c)
        if a <= 0.0:
            return False, False, 0.0, 0.0, 0.0, xa, xb
        return False, True, 2.0 * np.log(np.float64(op) / np.float64(k1)), b * b - a * c, 1.0 / a, xa, xb

    @njit(cache=True, inline="always")
    def _row_span(span, r2, det, inv_a, a, b, mx, dy, xa, xb):
        """The columns [xs, xe] ⊆ [xa, xb] of a pixel row (dy from the centre) on the chord of
        the ellipse a·dx² + 2b·dx·dy + c·dy² ≤ 2·ln(op/k1), where alpha can reach k1 = 1/255,
        widened by a pixel against rounding: only pixels the exact alpha test rejects are
        skipped, so results are unchanged. (xa, xb) when `span` is off; empty when xs > xe."""
        if not span:
            return xa, xb
        dy = np.float64(dy)
        disc = dy * dy * det + np.float64(a) * r2
        if disc < 0.0:
            return 1, 0
        h = np.sqrt(disc) * inv_a
        base = np.float64(mx) - np.float64(b) * dy * inv_a - 0.5
        return max(xa, int(np.ceil(base - h)) - 1), min(xb, int(np.floor(base + h)) + 1)

    # Arithmetic follows the dtype of `geom` (float32 or float64, for gradcheck): pixel
    # centres come in `centres_x/_y` and constants in `k` = (-0.5, 1/255, 0.99) of that dtype.

    @njit(cache=True)
    def _tile_forward(t, starts, lists, geom, x0, x1, y0, y1, cx, cy, k, color, depth, width, height, tiles_x,
                      min_weight, out_color, out_alpha, out_depth, counts, t_final, last, visible,
                      with_weights, cap, buf_g, buf_w, buf_li, t_stop, full):
        """Composite one tile front to back, Gaussian by Gaussian over its box: colour/alpha/
        depth, final transmittance, the last contributing list entry per pixel, `visible`;
        with `with_weights`, every weight ≥ min_weight goes to the tile's buffer (from
        cap[t]: Gaussian, weight, pixel within the tile) and counts[p] counts them. A pixel
        also stops once its transmittance is below `t_stop` (0: only the 3DGS rule). Without
        `full`, depth, `last` and `visible` are not written (a render without backward)."""
        tx0, ty0, tw, th = _tile_rect(t, tiles_x, width, height)
        T = np.ones(TILE * TILE, np.float64)
        done = np.zeros(TILE * TILE, np.bool_)
        n_done = 0
        n_px = tw * th
        C = color.shape[1]
        n_pairs = 0
        q = cap[t]
        k0, k1, k2 = k[0], k[1], k[2]
        for j in range(starts[t], starts[t + 1]):
            if n_done == n_px:
                break
            g = lists[j]
            mx, my, a, b, c, op = geom[g, 0], geom[g, 1], geom[g, 2], geom[g, 3], geom[g, 4], geom[g, 5]
            skip, span, r2, det, inv_a, xa, xb = _span_terms(a, b, c, op, k1, x0[g], x1[g], tx0, tw)
            if skip:
                continue
            for y in range(max(y0[g], ty0), min(y1[g], ty0 + th - 1) + 1):
                dy = cy[y] - my
                xs, xe = _row_span(span, r2, det, inv_a, a, b, mx, dy, xa, xb)
                row = (y - ty0) * TILE - tx0
                for x in range(xs, xe + 1):
                    li = row + x
                    if done[li]:
                        continue
                    dx = cx[x] - mx
                    power = k0 * (a * dx * dx + c * dy * dy) - b * dx * dy
                    if power > 0:
                        continue
                    araw = op * np.exp(power)
                    if araw < k1:
                        continue
                    alpha = min(araw, k2)
                    t_before = T[li]
                    test_t = t_before * (1.0 - np.float64(alpha))
                    if test_t < T_MIN:
                        done[li] = True
                        n_done += 1
                        continue
                    w = np.float64(alpha) * t_before
                    T[li] = test_t
                    if test_t < t_stop:
                        done[li] = True
                        n_done += 1
                    p = y * width + x
                    n_pairs += 1
                    if full:
                        visible[g] = True
                        last[p] = j
                    if C == 3:
                        out_color[p, 0] += w * color[g, 0]
                        out_color[p, 1] += w * color[g, 1]
                        out_color[p, 2] += w * color[g, 2]
                    else:
                        for ch in range(C):
                            out_color[p, ch] += w * color[g, ch]
                    out_alpha[p] += w
                    if full:
                        out_depth[p] += w * depth[g]
                    if with_weights and w >= min_weight:
                        buf_g[q] = g
                        buf_w[q] = w
                        buf_li[q] = li
                        q += 1
                        counts[p] += 1
        for li in range(TILE * TILE):
            if li // TILE < th and li % TILE < tw:
                t_final[(ty0 + li // TILE) * width + tx0 + li % TILE] = T[li]
        return n_pairs, q - cap[t]

    @njit(parallel=True, cache=True, nogil=True)
    def _forward(starts, lists, geom, x0, x1, y0, y1, cx, cy, k, color, depth, width, height, tiles_x, min_weight,
                 out_color, out_alpha, out_depth, counts, t_final, last, visible, with_weights, cap, buf_g, buf_w,
                 buf_li, used, t_stop, full):
        n_t = starts.shape[0] - 1
        pairs = np.zeros(n_t, np.int64)
        for t in prange(n_t):
            pairs[t], used[t] = _tile_forward(t, starts, lists, geom, x0, x1, y0, y1, cx, cy, k, color, depth, width,
                                              height, tiles_x, min_weight, out_color, out_alpha, out_depth, counts,
                                              t_final, last, visible, with_weights, cap, buf_g, buf_w, buf_li,
                                              t_stop, full)
        return pairs.sum()

    @njit(parallel=True, cache=True, nogil=True)
    def _scatter(cap, used, buf_g, buf_w, buf_li, crow, width, tiles_x, out_g, out_w):
        """Tile buffers → CSR arrays of W (rows = pixels), depth order kept in every row."""
        height = (crow.shape[0] - 1) // width
        for t in prange(cap.shape[0] - 1):
            tx0 = (t % tiles_x) * TILE
            ty0 = (t // tiles_x) * TILE
            cursor = np.zeros(TILE * TILE, np.int64)     # next slot of every pixel of the tile
            for li in range(TILE * TILE):
                y, x = ty0 + li // TILE, tx0 + li % TILE
                if y < height and x < width:
                    cursor[li] = crow[y * width + x]
            for q in range(cap[t], cap[t] + used[t]):
                li = buf_li[q]
                z = cursor[li]
                out_g[z] = buf_g[q]
                out_w[z] = buf_w[q]
                cursor[li] = z + 1

    @njit(cache=True)
    def _tile_backward(t, starts, lists, geom, x0, x1, y0, y1, cx, cy, k, color, depth, width, height, tiles_x,
                       t_final, last, g_color, g_alpha, g_depth, buf):
        """The 3DGS backward of one tile: back to front over its list, every pixel from its
        final transmittance, with S = Σ_{later} wⱼvⱼ; the gradient of list entry j goes to
        buf[j] (means2d 2, conic 3, opacity 1, colour C, depth 1)."""
        tx0, ty0, tw, th = _tile_rect(t, tiles_x, width, height)
        Tc = np.ones(TILE * TILE, np.float64)
        S = np.zeros(TILE * TILE, np.float64)
        j_end = starts[t] - 1          # the tile's last contributing list entry
        for li in range(TILE * TILE):
            if li // TILE < th and li % TILE < tw:
                p = (ty0 + li // TILE) * width + tx0 + li % TILE
                Tc[li] = t_final[p]
                j_end = max(j_end, last[p])
        C = color.shape[1]
        for j in range(j_end, starts[t] - 1, -1):
            g = lists[j]
            mx, my, a, b, c, op = geom[g, 0], geom[g, 1], geom[g, 2], geom[g, 3], geom[g, 4], geom[g, 5]
            skip, span, r2, det, inv_a, xa, xb = _span_terms(a, b, c, op, k[1], x0[g], x1[g], tx0, tw)
            if skip:
                continue
            for y in range(max(y0[g], ty0), min(y1[g], ty0 + th - 1) + 1):
                dy = cy[y] - my
                xs, xe = _row_span(span, r2, det, inv_a, a, b, mx, dy, xa, xb)
                for x in range(xs, xe + 1):
                    p = y * width + x
                    if j > last[p]:
                        continue
                    dx = cx[x] - mx
                    power = k[0] * (a * dx * dx + c * dy * dy) - b * dx * dy
                    if power > 0:
                        continue
                    G = np.exp(power)
                    araw = op * G
                    if araw < k[1]:
                        continue
                    alpha = np.float64(min(araw, k[2]))
                    li = (y - ty0) * TILE + (x - tx0)
                    Ti = Tc[li] / (1.0 - alpha)
                    w = alpha * Ti
                    v = g_alpha[p] + g_depth[p] * depth[g]
                    for ch in range(C):
                        v += g_color[p, ch] * color[g, ch]
                    d_alpha = Ti * v - S[li] / (1.0 - alpha)
                    d_raw = 0.0 if araw > k[2] else d_alpha
                    d_power = d_raw * araw
                    buf[j, 0] += d_power * (a * dx + b * dy)
                    buf[j, 1] += d_power * (b * dx + c * dy)
                    buf[j, 2] += -0.5 * d_power * dx * dx
                    buf[j, 3] += -d_power * dx * dy
                    buf[j, 4] += -0.5 * d_power * dy * dy
                    buf[j, 5] += d_raw * G
                    for ch in range(C):
                        buf[j, 6 + ch] += w * g_color[p, ch]
                    buf[j, 6 + C] += w * g_depth[p]
                    S[li] += w * v
                    Tc[li] = Ti

    @njit(parallel=True, cache=True, nogil=True)
    def _backward(starts, lists, geom, x0, x1, y0, y1, cx, cy, k, color, depth, width, height, tiles_x,
                  t_final, last, g_color, g_alpha, g_depth, n_gaussians):
        buf = np.zeros((lists.shape[0], 7 + color.shape[1]), np.float64)
        n_t = starts.shape[0] - 1
        for t in prange(n_t):
            _tile_backward(t, starts, lists, geom, x0, x1, y0, y1, cx, cy, k, color, depth, width, height, tiles_x,
                           t_final, last, g_color, g_alpha, g_depth, buf)
        acc = np.zeros((n_gaussians, buf.shape[1]), np.float64)
        for j in range(lists.shape[0]):      # serial reduction: deterministic, no atomics
            g = lists[j]
            for q in range(buf.shape[1]):
                acc[g, q] += buf[j, q]
        return acc

    @njit(parallel=True, cache=True, nogil=True)
    def _csr_transpose(crow, col, val, n_cols, n_chunks):
        """Counting sort by column in `n_chunks` row blocks: one histogram per block, then
        every block writes its entries from its own cursors, so the rows of every column
        stay in increasing order (the same arrays as a serial counting sort). Each entry is
        written once, as its row and its float32 weight's bits packed in one int64, then
        unpacked in one streaming pass: one random write per entry instead of two (1.35×
        on dev s11's views, one thread). `nnz` < 2³¹ (checked by `csr_transpose`)."""
        n_rows = crow.shape[0] - 1
        nnz = col.shape[0]
        bounds = np.empty(n_chunks + 1, np.int64)      # row blocks of about equal nnz
        r = 0
        for c in range(n_chunks + 1):
            target = nnz * c // n_chunks
            while r < n_rows and crow[r] < target:
                r += 1
            bounds[c] = r
        bounds[n_chunks] = n_rows
        hist = np.zeros((n_chunks, n_cols + 1), np.int32)
        for c in prange(n_chunks):
            h = hist[c]
            for q in range(crow[bounds[c]], crow[bounds[c + 1]]):
                h[col[q] + 1] += 1
        crow_t = np.zeros(n_cols + 1, np.int64)
        for g in range(n_cols):
            tot = 0
            for c in range(n_chunks):
                tot += hist[c, g + 1]
            crow_t[g + 1] = crow_t[g] + tot
        for g in range(n_cols):                        # hist[c, g] := start of block c in column g
            start = crow_t[g]
            for c in range(n_chunks):
                h = hist[c, g + 1]
                hist[c, g] = start
                start += h
        bits = val.view(np.int32)
        packed = np.empty(nnz, np.int64)
        for c in prange(n_chunks):
            cursor = hist[c]
            for rr in range(bounds[c], bounds[c + 1]):
                row = np.int64(rr) << 32
                for q in range(crow[rr], crow[rr + 1]):
                    k = col[q]
                    z = cursor[k]
                    packed[z] = row | (np.int64(bits[q]) & 0xFFFFFFFF)
                    cursor[k] = z + 1
        col_t = np.empty(nnz, np.int32)
        bits_t = np.empty(nnz, np.int32)
        for z in prange(nnz):
            e = packed[z]
            col_t[z] = np.int32(e >> 32)
            bits_t[z] = np.int32(e & 0xFFFFFFFF)
        return crow_t, col_t, bits_t.view(np.float32)


    def _serial_twin(kernel):
        """`kernel` compiled without `parallel` (its prange runs as range), under a name of its own
        so that numba's cache, which keys on the function's name, keeps both versions."""
        f = kernel.py_func
        g = types.FunctionType(f.__code__, f.__globals__, f.__name__ + "_serial", f.__defaults__, f.__closure__)
        g.__qualname__ = f.__qualname__ + "_serial"
        return njit(cache=True, nogil=True)(g)

    _SERIAL = {k: _serial_twin(k) for k in (_forward, _scatter, _backward, _csr_transpose)}

_PARALLEL_LAUNCH = threading.Lock()


def _launch(kernel, *args):
    """Run a parallel kernel: its serial twin when this thread's numba pool has one thread (any
    number of threads may do so at once), else the kernel itself, one launch at a time (numba's
    work-queue layer aborts on concurrent launches from several threads)."""
    if numba.get_num_threads() <= 1:
        return _SERIAL[kernel](*args)
    with _PARALLEL_LAUNCH:
        return kernel(*args)


def _require() -> None:
    if numba is None:
        raise ImportError("the 'numba' rasteriser backend needs the numba package (pip install numba)")


class _Tiles:
    """Depth order, integer pixel boxes and 16×16 tile lists of one projected view, with
    the geometry rows (mx, my, a, b, c, opacity) as numpy in the projection's dtype."""

    def __init__(self, proj: Projected, width: int, height: int, boxes: tuple | None = None):
        """`boxes`: (x0, x1, y0, y1 as int32 numpy, zero where not ok; ok as bool numpy) when
        already computed (`project_frozen`), else from `pixel_boxes`."""
        _require()
        numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
        with torch.no_grad():
            if boxes is None:
                x0, x1, y0, y1, ok = pixel_boxes(proj, width, height)
                self.boxes = tuple(torch.where(ok, v, torch.zeros_like(v)).to(torch.int32).cpu().numpy()
                                   for v in (x0, x1, y0, y1))
                ok = ok.cpu().numpy()
            else:
                self.boxes, ok = tuple(boxes[:4]), boxes[4]
            idx = np.flatnonzero(ok)
            # a stable sort has one answer: numpy's is about twice as fast as torch's on the CPU,
            # the radix sort of the depths' bits several times faster again
            depth = proj.depth.detach().cpu().numpy()[idx]
            if depth.dtype == np.float32 and (depth.size == 0 or depth.min() > 0):   # positive: bits sort as values
                order = _depth_order(depth.view(np.uint32), idx.astype(np.int32))
            else:
                order = idx[np.argsort(depth, kind="stable")].astype(np.int32)
            self.geom = torch.cat([proj.means2d, proj.conic, proj.opacity[:, None]], 1).detach().cpu() \
                .contiguous().numpy()
        dt = self.geom.dtype
        self.width, self.height = width, height
        self.tiles_x = -(-width // TILE)
        self.starts, self.lists, self.cap = _bin_tiles(order, *self.boxes, self.tiles_x, -(-height // TILE))
        self.cx = (np.arange(width) + 0.5).astype(dt)
        self.cy = (np.arange(height) + 0.5).astype(dt)
        self.k = np.array([-0.5, ALPHA_MIN, ALPHA_MAX], dt)

    def args(self):
        return (self.starts, self.lists, self.geom, *self.boxes, self.cx, self.cy, self.k)

    def forward(self, color: np.ndarray, depth: np.ndarray, min_weight: float = 0.0, with_weights: bool = False,
                t_stop: float = 0.0, full: bool = True):
        """One pass: colour P×C, alpha, depth (float64), final transmittance, last list entry
        per pixel, visible, n_pairs, and (with `with_weights`) the CSR arrays of W. `t_stop`: a
        pixel stops once its transmittance is below it (0: the 3DGS rule alone); the backward
        pass assumes 0. Without `full`, depth stays 0, last −1 and visible False (what a render
        that needs no backward skips: 6 % of the pass on dev s11)."""
        W, H = self.width, self.height
        P, C, N = W * H, color.shape[1], color.shape[0]
        out_color = np.zeros((P, C), np.float64)
        out_alpha = np.zeros(P, np.float64)
        out_depth = np.zeros(P, np.float64)
        counts = np.zeros(P, np.int64)
        t_final = np.ones(P, np.float64)
        last = np.full(P, -1, np.int64)
        visible = np.zeros(N, np.bool_)
        n_buf = int(self.cap[-1]) if with_weights else 1
        buf_g, buf_w, buf_li = np.empty(n_buf, np.int32), np.empty(n_buf, np.float32), np.empty(n_buf, np.uint8)
        used = np.zeros(len(self.cap) - 1, np.int64)
        n_pairs = _launch(_forward, *self.args(), color, depth, W, H, self.tiles_x, float(max(min_weight, 0.0)),
                          out_color, out_alpha, out_depth, counts, t_final, last, visible, with_weights, self.cap,
                          buf_g, buf_w, buf_li, used, float(t_stop), bool(full))
        csr = None
        if with_weights:
            crow = np.zeros(P + 1, np.int64)
            np.cumsum(counts, out=crow[1:])
            out_g = np.empty(int(crow[-1]), np.int32)
            out_w = np.empty(int(crow[-1]), np.float32)
            _launch(_scatter, self.cap, used, buf_g, buf_w, buf_li, crow, W, self.tiles_x, out_g, out_w)
            csr = (crow, out_g, out_w)
        return out_color, out_alpha, out_depth, t_final, last, visible, int(n_pairs), csr


class _Composite(torch.autograd.Function):
    """Compositing through the compiled kernels, with the 3DGS backward (also compiled)."""

    @staticmethod
    def forward(ctx, means2d, conic, opacity, color, depth, valid, cov2d, width, height):
        tiles = _Tiles(Projected(means2d.detach(), depth.detach(), conic.detach(), cov2d.detach(), opacity.detach(),
                                 color.detach(), valid), width, height)
        col = color.detach().cpu().contiguous().numpy()
        dep = depth.detach().cpu().contiguous().numpy()
        out_c, out_a, out_d, t_final, last, visible, n_pairs, _ = tiles.forward(col, dep)
        ctx.saved = (tiles, col, dep, t_final, last)
        dt = color.dtype
        vis, pairs = torch.from_numpy(visible), torch.tensor(n_pairs)
        ctx.mark_non_differentiable(vis, pairs)
        return (torch.from_numpy(out_c).to(dt), torch.from_numpy(out_a).to(dt), torch.from_numpy(out_d).to(dt),
                vis, pairs)

    @staticmethod
    def backward(ctx, g_color, g_alpha, g_depth, _g_vis, _g_pairs):
        tiles, col, dep, t_final, last = ctx.saved
        acc = _launch(_backward, *tiles.args(), col, dep, tiles.width, tiles.height, tiles.tiles_x, t_final,
                      last, g_color.detach().to(torch.float64).contiguous().numpy(),
                      g_alpha.detach().to(torch.float64).contiguous().numpy(),
                      g_depth.detach().to(torch.float64).contiguous().numpy(), col.shape[0])
        a = torch.from_numpy(acc).to(g_color.dtype)
        C = col.shape[1]
        return a[:, 0:2], a[:, 2:5], a[:, 5], a[:, 6:6 + C], a[:, 6 + C], None, None, None, None


def rasterize_numba(gaussians: Gaussians, camera: Camera, sh_degree: int | None = None,
                    background: torch.Tensor | None = None, override_color: torch.Tensor | None = None,
                    near: float = 0.01) -> RenderOutput:
    """The `rasterize` contract on CPU tensors, differentiable (projection under autograd,
    compositing forward and backward in the compiled kernels)."""
    if gaussians.means.device.type != "cpu":
        raise ValueError("the 'numba' rasteriser runs on CPU tensors; use 'torch' or 'gsplat' on CUDA")
    proj = project(gaussians, camera, sh_degree, override_color, near)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    W, H = camera.width, camera.height
    color, alpha, depth, visible, n_pairs = _Composite.apply(means2d, proj.conic, proj.opacity, proj.color, proj.depth,
                                                    proj.valid, proj.cov2d, W, H)
    if background is not None:
        color = color + (1.0 - alpha)[:, None] * background.to(color)
    radii = torch.zeros(len(gaussians), dtype=torch.int32)
    if visible.any():
        radii[visible] = screen_radius(proj)[visible].to(torch.int32)
    return RenderOutput(color.reshape(H, W, -1), alpha.reshape(H, W), depth.reshape(H, W), radii, visible,
                        means2d, int(n_pairs))


def render_with_weights(gaussians: Gaussians, camera: Camera, colors: torch.Tensor, min_weight: float = 0.0,
                        near: float = 0.01, t_stop: float = 0.0, cov3d: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, "WeightsCSR"]:
    """One forward pass giving the H×W×C render of `colors` (N×C) and W_view as CSR. With
    `t_stop` > 0 a pixel stops compositing once its transmittance is below it: with t_stop ≤
    min_weight every weight dropped that way is below min_weight (w = α·T < T), so W is the
    same, and each channel of the render loses less than t_stop × its largest colour. `cov3d`:
    `gaussians.covariances()` when the caller keeps them (float32: projected by the compiled
    `project_frozen`)."""
    with torch.no_grad():
        W, H = camera.width, camera.height
        if cov3d is not None and cov3d.dtype == torch.float32 and gaussians.means.dtype == torch.float32:
            proj, boxes = project_frozen(gaussians, camera, colors, near, cov3d)
            tiles = _Tiles(proj, W, H, boxes)
        else:
            proj = project(gaussians, camera, 0, colors, near, cov3d)
            tiles = _Tiles(proj, W, H)
        col, *_, (crow, g, w) = tiles.forward(proj.color.float().contiguous().numpy(),
                                              proj.depth.float().contiguous().numpy(), min_weight, True, t_stop,
                                              full=False)
    return (torch.from_numpy(col.astype(np.float32)).reshape(H, W, -1),
            WeightsCSR(crow, g, w, H, W, len(gaussians)))


def project_frozen(gaussians: Gaussians, camera: Camera, colors: torch.Tensor, near: float,
                   cov3d: torch.Tensor) -> tuple[Projected, tuple]:
    """`projection.project` (SH degree 0 with `colors`) and its pixel boxes by the compiled
    `_project_frozen`, for float32 geometry that is not optimised (no autograd): `project`'s
    tensors bit for bit, the boxes within a pixel where alpha < 1/255 (tested). Returns the
    `Projected` (torch views of the numpy arrays) and the `_Tiles` boxes (x0, x1, y0, y1, ok)."""
    _require()
    n = len(gaussians)
    f32 = np.float32
    means = gaussians.means.detach().cpu().contiguous().numpy()
    opacity = gaussians.opacities.detach()
    opac = opacity.cpu().contiguous().numpy()
    cov = cov3d.detach().cpu().contiguous().numpy()
    R = np.ascontiguousarray(np.asarray(camera.R, f32))
    t = np.ascontiguousarray(np.asarray(camera.t, f32).reshape(3))
    f = np.array([camera.fx, camera.fy], f32)
    c = np.array([camera.cx, camera.cy], f32)
    lim = np.array(jacobian_limits(camera), f32)
    means2d, depth = np.empty((n, 2), f32), np.empty(n, f32)
    conic, cov2d = np.empty((n, 3), f32), np.empty((n, 3), f32)
    valid = np.empty(n, np.bool_)
    boxes = np.empty((4, n), np.int32)
    ok = _project_frozen(means, cov, opac, R, t, f, c, lim, f32(near), camera.width, camera.height, f32(ALPHA_MIN),
                         f32(DILATION), means2d, depth, conic, cov2d, valid, boxes)
    color = colors if colors.dim() == 2 else colors[:, None]
    tt = torch.from_numpy
    proj = Projected(tt(means2d), tt(depth), tt(conic), tt(cov2d), opacity, color, tt(valid))
    return proj, (boxes[0], boxes[1], boxes[2], boxes[3], ok)


class WeightsCSR:
    """W_view as CSR numpy arrays (rows = pixels y·W + x, columns = Gaussians), with
    the `BlendWeights` view of the same triples."""

    def __init__(self, crow: np.ndarray, col: np.ndarray, val: np.ndarray, height: int, width: int, n_gaussians: int):
        self.crow, self.col, self.val = crow, col, val
        self.height, self.width, self.n_gaussians = height, width, n_gaussians

    def transpose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSR arrays of Wᵀ (Gaussians × pixels), by a counting sort (order kept)."""
        return csr_transpose(self.crow, self.col, self.val, self.n_gaussians)

    def to_blend_weights(self) -> BlendWeights:
        pix = torch.repeat_interleave(torch.arange(self.height * self.width), torch.from_numpy(np.diff(self.crow)))
        return BlendWeights(pix, torch.from_numpy(self.col).long(), torch.from_numpy(self.val), self.height, self.width,
                            self.n_gaussians)


def csr_transpose(crow: np.ndarray, col: np.ndarray, val: np.ndarray, n_cols: int):
    """(crow_t, col_t, val_t) of the transpose of a CSR matrix with `n_cols` columns."""
    _require()
    if len(col) >= 2 ** 31:
        raise ValueError(f"csr_transpose: {len(col)} entries; at most 2**31 - 1 (int32 cursors)")
    return _launch(_csr_transpose, np.ascontiguousarray(crow, np.int64), np.ascontiguousarray(col, np.int32),
                   np.ascontiguousarray(val, np.float32), int(n_cols), max(1, numba.get_num_threads()))


def blend_weights_numba(gaussians: Gaussians, camera: Camera, min_weight: float = 0.0, near: float = 0.01) -> BlendWeights:
    """`blend_weights` through the compiled tile rasteriser."""
    zeros = torch.zeros(len(gaussians), 1)
    _, csr = render_with_weights(gaussians, camera, zeros, min_weight, near)
    return csr.to_blend_weights()
