"""Variants of Wᵀ's counting sort on a dev scene's 25 views (the GT cameras at 320×240), one process, one
thread: the kernel before 1583db3, two serial ones, and the shipped one (`numba_backend.csr_transpose`);
all give the same arrays (asserted). Usage: ab_transpose.py SCENE; prints the medians in ms."""
import sys, time
sys.path.insert(0, "/work/main/benchmarks/2026-12-23c/scripts")
from common import render_setup
from pathlib import Path
import numpy as np, torch
from numba import njit
from oscd_core.render import numba_backend as nb

@njit(cache=False, nogil=True)
def tr32(crow, col, val, n_cols):
    n_rows = crow.shape[0] - 1
    nnz = col.shape[0]
    cur = np.zeros(n_cols + 1, np.int32)
    for q in range(nnz):
        cur[col[q] + 1] += 1
    crow_t = np.empty(n_cols + 1, np.int64)
    crow_t[0] = 0
    for g in range(n_cols):
        crow_t[g + 1] = crow_t[g] + cur[g + 1]
        cur[g] = crow_t[g]
    col_t = np.empty(nnz, np.int32)
    val_t = np.empty(nnz, val.dtype)
    for r in range(n_rows):
        for q in range(crow[r], crow[r + 1]):
            c = col[q]
            z = cur[c]
            col_t[z] = r
            val_t[z] = val[q]
            cur[c] = z + 1
    return crow_t, col_t, val_t

@njit(cache=False, nogil=True)
def tr_pack(crow, col, val, n_cols):
    n_rows = crow.shape[0] - 1
    nnz = col.shape[0]
    cur = np.zeros(n_cols + 1, np.int32)
    for q in range(nnz):
        cur[col[q] + 1] += 1
    crow_t = np.empty(n_cols + 1, np.int64)
    crow_t[0] = 0
    for g in range(n_cols):
        crow_t[g + 1] = crow_t[g] + cur[g + 1]
        cur[g] = crow_t[g]
    vi = val.view(np.int32)
    packed = np.empty(nnz, np.int64)
    for r in range(n_rows):
        for q in range(crow[r], crow[r + 1]):
            c = col[q]
            z = cur[c]
            packed[z] = (np.int64(r) << 32) | (np.int64(vi[q]) & 0xFFFFFFFF)
            cur[c] = z + 1
    col_t = np.empty(nnz, np.int32)
    val_t = np.empty(nnz, np.int32)
    for z in range(nnz):
        p = packed[z]
        col_t[z] = np.int32(p >> 32)
        val_t[z] = np.int32(p & 0xFFFFFFFF)
    return crow_t, col_t, val_t.view(np.float32)

from numba import prange


@njit(parallel=True, cache=False, nogil=True)
def tr_before(crow, col, val, n_cols, n_chunks):
    """Counting sort by column in `n_chunks` row blocks: one histogram per block, then
    every block writes its entries from its own cursors, so the rows of every column
    stay in increasing order (the same arrays as a serial counting sort)."""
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
    hist = np.zeros((n_chunks, n_cols + 1), np.int64)
    for c in prange(n_chunks):
        for q in range(crow[bounds[c]], crow[bounds[c + 1]]):
            hist[c, col[q] + 1] += 1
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
    col_t = np.empty(nnz, np.int32)
    val_t = np.empty(nnz, val.dtype)
    for c in prange(n_chunks):
        for rr in range(bounds[c], bounds[c + 1]):
            for q in range(crow[rr], crow[rr + 1]):
                z = hist[c, col[q]]
                col_t[z] = rr
                val_t[z] = val[q]
                hist[c, col[q]] = z + 1
    return crow_t, col_t, val_t


det, cfg, cams = render_setup(Path(sys.argv[1]))
g = det.gaussians; mw = cfg.fusion.min_weight
T = {}
for cam in cams:
    colors = g.colors(torch.as_tensor(cam.center, dtype=g.means.dtype), det._sh_degree)
    rgb, csr = nb.render_with_weights(g, cam, colors, mw, t_stop=mw, cov3d=det._cov3d)
    a = csr.transpose()
    b = tr32(csr.crow, csr.col, csr.val, csr.n_gaussians)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    for blocks in (1, 3):
        d = tr_before(csr.crow.astype(np.int64), csr.col, csr.val, csr.n_gaussians, blocks)
        assert all(np.array_equal(x, y) for x, y in zip(a, d))
    c = tr_pack(csr.crow, csr.col, csr.val, csr.n_gaussians)
    assert all(np.array_equal(x, y) for x, y in zip(a, c))
    variants = (("before (d22cb8d)", lambda: tr_before(csr.crow, csr.col, csr.val, csr.n_gaussians, 1)),
                ("serial, int32 cursors", lambda: tr32(csr.crow, csr.col, csr.val, csr.n_gaussians)),
                ("chunked, packed (shipped)", lambda: csr.transpose()),
                ("serial, packed", lambda: tr_pack(csr.crow, csr.col, csr.val, csr.n_gaussians)))
    for name, f in variants:
        t0 = time.perf_counter(); f(); T.setdefault(name, []).append((time.perf_counter() - t0) * 1e3)
print({k: round(float(np.median(v)), 2) for k, v in T.items()})
