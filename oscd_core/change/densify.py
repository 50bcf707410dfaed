"""Online densification of the change Gaussians, in weight space (issue 13).

R_change keeps R_ref's geometry, so one large reference Gaussian that covers both changed
and unchanged pixels (a floor splat half under an added box) has one change value for both:
the fused map either misses that part of the change or paints a halo beside it. The
official code splits such Gaussians (large view-space gradient) in its online loop. Here
R_ref's render must stay what it is (the cue and W_view come from it, and W_view of a
spilled view is immutable on disk), so a split only *partitions* the parent's blending
weights between two children: at each pixel of the parent's footprint the children take
the shares ρ and 1 − ρ of its weight, the ratio of the two child Gaussians' densities
(children at ∓0.8σ along the split axis with σ × 0.6 there, as 3DGS's split places them in
expectation): a logistic in the pixel's offset t along the projected axis (t in units of
the projected σ), ρ = sigmoid(`SLOPE`·t). Every pixel keeps its total weight, so R_ref's
opacity and render do not change; a view's matrix becomes W_view + D_view, where D_view
(rebuilt from the split log when a view is used, a few entries per split Gaussian) moves
weight from the split Gaussians' columns to their children's.

When (`fusion.split_*`): once per frame, after step `split_step` of its n_iter, on the
current frame. A slot is split when at least `split_min_fraction` of its weight mass lies
on pixels L_SSF pushes up (C above the loss's adaptive threshold 2·mean(M̃)/(1 + mean(M̃)²))
and as much on pixels it pushes down, with a mass ≥ `split_min_pixels`; the axis is the
principal axis whose image best separates the two sides (the centroids of the two masses).
The children inherit d and its Adam moments, so the maps do not move at the split.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from ..camera import Camera
from ..gaussians import Gaussians

#: child offset (in σ along the split axis) and child σ factor along it
OFFSET, SHRINK = 0.8, 0.6
#: the log-ratio of the two children's densities per σ of offset: 2·OFFSET / SHRINK²
SLOPE = 2.0 * OFFSET / SHRINK ** 2
MIN_AXIS_PX = 0.5     # a split axis shorter than this in a view does not partition it (ρ = ½)


@dataclass
class _Table:
    """One view's share of the split log: the entries of every split origin's column
    (pixel, weight, origin), the (entry, leaf slot, share) triples, and D_view / D_viewᵀ."""

    batches: int
    pix: torch.Tensor       # E int64
    w: torch.Tensor         # E float32
    origin: torch.Tensor    # E int64
    t_entry: torch.Tensor   # L int64 (into the entries)
    t_slot: torch.Tensor    # L int64
    t_share: torch.Tensor   # L float32
    D: torch.Tensor | None = None
    DT: torch.Tensor | None = None


def _empty_table() -> _Table:
    i, f = torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.float32)
    return _Table(0, i, f, i, i, i, f)


def _csr(rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor, n_rows: int, n_cols: int) -> torch.Tensor:
    """A sparse CSR matrix from (row, col, value) triples without duplicates."""
    order = torch.argsort(rows, stable=True)
    crow = torch.zeros(n_rows + 1, dtype=torch.int64)
    crow[1:] = torch.cumsum(torch.bincount(rows, minlength=n_rows), 0)
    return torch.sparse_csr_tensor(crow, cols[order], vals[order].contiguous(), (n_rows, n_cols))


def _project_axes(camera: Camera, centers: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2D means (B×2) and images of the axis vectors (B×2, by the projection's Jacobian)."""
    eps = 1e-3
    uv, _ = camera.project(centers)
    uv2, _ = camera.project(centers + eps * axes)
    return uv, (uv2 - uv) / eps


class Splits:
    """The split log of one round and the current geometry of every slot (float64; slot i <
    n0 starts as reference Gaussian i). Per-view tables live in a bounded LRU (not pickled)."""

    def __init__(self, geometry: Gaussians, table_capacity: int = 0):
        g = geometry.detach().to("cpu")
        self.n0 = len(g)
        self.mean = g.means.double().clone()
        self.rot = g.rotations().double()
        self.scale = g.scales.double().clone()
        self.origin = torch.arange(self.n0, dtype=torch.int64)
        self.batches: list[dict[str, np.ndarray]] = []
        self.capacity = table_capacity
        self._tables: OrderedDict[int, _Table] = OrderedDict()

    def __getstate__(self):
        s = dict(self.__dict__)
        s["_tables"] = OrderedDict()
        return s

    def __setstate__(self, s):
        self.__dict__.update(s)

    def copy(self) -> "Splits":
        import copy

        new = copy.copy(self)
        new.mean, new.rot, new.scale, new.origin = (t.clone() for t in (self.mean, self.rot, self.scale, self.origin))
        new.batches = list(self.batches)
        new._tables = OrderedDict()
        return new

    @property
    def n_total(self) -> int:
        return int(self.origin.numel())

    @property
    def n_split(self) -> int:
        return self.n_total - self.n0

    # -- the log ---------------------------------------------------------------------
    def split(self, slots: torch.Tensor, axis_index: torch.Tensor) -> torch.Tensor:
        """Split `slots` along their principal axes `axis_index` (0–2); returns the new slots'
        indices (the + children; each slot keeps its index as the − child)."""
        slots = slots.long()
        b = slots.numel()
        rows = torch.arange(b)
        axes = self.rot[slots][rows, :, axis_index.long()] * self.scale[slots][rows, axis_index.long()][:, None]
        centers = self.mean[slots].clone()
        child = torch.arange(self.n_total, self.n_total + b, dtype=torch.int64)
        self.batches.append({"slot": slots.numpy().copy(), "child": child.numpy().copy(),
                             "center": centers.numpy().copy(), "axis": axes.numpy().copy()})
        shrink = torch.ones(b, 3, dtype=torch.float64)
        shrink[rows, axis_index.long()] = SHRINK
        new_scale = self.scale[slots] * shrink
        self.mean[slots] = centers - OFFSET * axes
        self.scale[slots] = new_scale
        self.mean = torch.cat([self.mean, centers + OFFSET * axes])
        self.scale = torch.cat([self.scale, new_scale])
        self.rot = torch.cat([self.rot, self.rot[slots]])
        self.origin = torch.cat([self.origin, self.origin[slots]])
        return child

    # -- per view --------------------------------------------------------------------
    def table(self, i: int, view) -> _Table:
        """View i's table, up to date with the log (built or extended on use)."""
        t = self._tables.pop(i, None) or _empty_table()
        if t.batches < len(self.batches):
            for batch in self.batches[t.batches:]:
                t = self._apply(t, view, batch)
            t.batches = len(self.batches)
            t.D = t.DT = None
        self._tables[i] = t
        while self.capacity > 0 and len(self._tables) > self.capacity:
            self._tables.popitem(last=False)
        return t

    def _apply(self, t: _Table, view, batch: dict[str, np.ndarray]) -> _Table:
        slots = torch.from_numpy(batch["slot"])
        origins = self.origin[slots]
        # entries of origins the table does not hold yet: their whole column in this view
        known = torch.zeros(self.n0, dtype=torch.bool)
        known[t.origin] = True
        new_o = torch.unique(origins[~known[origins]])
        if new_o.numel():
            crow_t, col_t, val_t = view.crow_t.long(), view.col_t, view.val_t
            start, count = crow_t[new_o], crow_t[new_o + 1] - crow_t[new_o]
            keep = count > 0
            new_o, start, count = new_o[keep], start[keep], count[keep]
            if new_o.numel():
                pos = torch.repeat_interleave(start - torch.cumsum(count, 0) + count, count) + \
                    torch.arange(int(count.sum()))
                e0 = t.pix.numel()
                n_new = pos.numel()
                t.t_entry = torch.cat([t.t_entry, torch.arange(e0, e0 + n_new)])
                t.t_slot = torch.cat([t.t_slot, torch.repeat_interleave(new_o, count)])
                t.t_share = torch.cat([t.t_share, torch.ones(n_new)])
                t.pix = torch.cat([t.pix, col_t[pos].long()])
                t.w = torch.cat([t.w, val_t[pos].float()])
                t.origin = torch.cat([t.origin, torch.repeat_interleave(new_o, count)])
        # triples of the split slots: the + child takes ρ of the share, the slot keeps 1 − ρ
        where = torch.full((self.n_total,), -1, dtype=torch.int64)
        where[slots] = torch.arange(slots.numel())
        j = where[t.t_slot]
        sel = torch.nonzero(j >= 0).squeeze(1)
        if sel.numel():
            jj = j[sel].numpy()
            uv, u = _project_axes(view.camera, batch["center"], batch["axis"])
            p = t.pix[t.t_entry[sel]].numpy()
            px = (p % view.width).astype(np.float64) + 0.5 - uv[jj, 0]
            py = (p // view.width).astype(np.float64) + 0.5 - uv[jj, 1]
            uu = u[jj]
            n2 = (uu * uu).sum(1)
            tt = (px * uu[:, 0] + py * uu[:, 1]) / np.maximum(n2, 1e-12)
            rho = np.where(n2 >= MIN_AXIS_PX ** 2, 1.0 / (1.0 + np.exp(-SLOPE * np.clip(tt, -50, 50))), 0.5)
            rho = torch.from_numpy(rho.astype(np.float32))
            share = t.t_share[sel]
            t.t_share[sel] = share * (1.0 - rho)
            t.t_entry = torch.cat([t.t_entry, t.t_entry[sel]])
            t.t_slot = torch.cat([t.t_slot, torch.from_numpy(batch["child"])[j[sel]]])
            t.t_share = torch.cat([t.t_share, share * rho])
        return t

    def matrices(self, i: int, view) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(D_view, D_viewᵀ) as sparse CSR (P × n_total, n_total × P), or None when the log is
        empty: W_view (padded to n_total columns) + D_view is the view's effective matrix."""
        if not self.batches:
            return None
        t = self.table(i, view)
        if t.D is None:
            import warnings

            n = self.n_total
            # one entry per triple: the origin keeps its index as a leaf, so its triple carries
            # w·(share − 1) (W_view already holds w there) and the other leaves w·share
            rows = t.pix[t.t_entry]
            own = t.t_slot == t.origin[t.t_entry]
            vals = t.w[t.t_entry] * (t.t_share - own.float())
            P = view.n_pixels
            warnings.filterwarnings("ignore", message="Sparse (CSR tensor support|invariant checks)")
            t.D = _csr(rows, t.t_slot, vals, P, n)
            t.DT = _csr(t.t_slot, rows, vals, n, P)
        return t.D, t.DT


def effective_render(view, values: torch.Tensor, extra) -> torch.Tensor:
    """W_eff · values (H·W): W_view on the first n0 values, plus D_view on all of them."""
    W, _ = view.matrices()
    m = torch.mv(W, values[:view.n_gaussians].contiguous())
    if extra is not None:
        m = m + torch.mv(extra[0], values)
    return m


def effective_transpose(view, pixel_values: torch.Tensor, n_total: int, extra) -> torch.Tensor:
    """W_effᵀ · pixel_values: a vector (H·W → n_total) or a dense H·W × k matrix (→ n_total × k)."""
    _, WT = view.matrices()
    prod = torch.mv if pixel_values.dim() == 1 else torch.sparse.mm
    g = prod(WT, pixel_values)
    if n_total > g.shape[0]:
        g = torch.cat([g, g.new_zeros((n_total - g.shape[0],) + tuple(g.shape[1:]))])
    if extra is not None:
        g = g + prod(extra[1], pixel_values)
    return g


def split_candidates(state, i: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The slots of view i to split and their split axes (0–2), by the rule in the module
    docstring; at most `split_max_per_frame`, the most conflicted first."""
    cfg = state.config
    v = state.views[i]
    extra = state.split_matrices(i)
    n = state.d.numel()
    c = state.values()
    M = torch.sigmoid(effective_render(v, c, extra).clamp(0.0, 1.0))
    mean_m = float(M.mean())
    up = (v.cue > 2.0 * mean_m / (1.0 + mean_m * mean_m)).float()
    P = v.n_pixels
    idx = torch.arange(P)
    xs = (idx % v.width).float() + 0.5
    ys = (idx // v.width).float() + 0.5
    X = torch.stack([torch.ones(P), up, up * xs, up * ys, xs, ys], 1)
    S = effective_transpose(v, X, n, extra)
    mass, up_m = S[:, 0], S[:, 1]
    down_m = mass - up_m
    f = cfg.split_min_fraction
    cand = (mass >= cfg.split_min_pixels) & (up_m >= f * mass) & (down_m >= f * mass)
    room = cfg.split_max_per_frame
    if cfg.split_max_slots > 0:
        room = min(room, cfg.split_max_slots - (n - v.n_gaussians))
    sel = torch.nonzero(cand).squeeze(1)
    if sel.numel() == 0 or room <= 0:
        return sel[:0], sel[:0]
    score = torch.minimum(up_m[sel], down_m[sel])
    k = min(room, sel.numel())
    sel = sel[torch.topk(score, k).indices]
    um, dm = up_m[sel].clamp_min(1e-12)[:, None], down_m[sel].clamp_min(1e-12)[:, None]
    cu = S[sel, 2:4] / um
    cd = (S[sel, 4:6] - S[sel, 2:4]) / dm
    gdir = (cu - cd).double().numpy()
    geo = state.ensure_splits()
    centers = geo.mean[sel].numpy()
    best_score = np.zeros(sel.numel())
    best_axis = np.zeros(sel.numel(), dtype=np.int64)
    best_len = np.zeros(sel.numel())
    for a in range(3):
        ax = (geo.rot[sel][:, :, a] * geo.scale[sel][:, a:a + 1]).numpy()
        _, u = _project_axes(v.camera, centers, ax)
        s = np.abs((u * gdir).sum(1))
        better = s > best_score
        best_score = np.where(better, s, best_score)
        best_axis = np.where(better, a, best_axis)
        best_len = np.where(better, np.linalg.norm(u, axis=1), best_len)
    ok = torch.from_numpy((best_score > 0) & (best_len >= MIN_AXIS_PX))
    return sel[ok], torch.from_numpy(best_axis)[ok]


def split_step(state, i: int) -> int:
    """Split view i's conflicted slots (children inherit d and Adam moments); returns how many."""
    slots, axes = split_candidates(state, i)
    if slots.numel() == 0:
        return 0
    state.ensure_splits().split(slots, axes)
    for name in ("d", "exp_avg", "exp_avg_sq"):
        t = getattr(state, name)
        setattr(state, name, torch.cat([t, t[slots]]))
    return int(slots.numel())

