"""Appearance adaptation of the kept Gaussians (METHOD.md §5; issue 11; step 1b of `update_scene`).

With the geometry fixed, a render is linear in the Gaussians' colours: a pixel is
m(p) = Σᵢ w(p, i)·cᵢ (the fusion's sparse blending weights, `render.blend_weights`).
A round's lighting (moved light, exposure, white balance, gamma) changes the colours,
not the surfaces, so the kept Gaussians' DC colour offsets δ solve one regularised
linear least-squares problem over all training frames, outside the changed pixels:

    min_δ  Σ_views ‖W_view δ − (I_view − R_view)‖² + β Σ_anchors ‖W_anchor δ‖² + λ ‖δ‖²

The anchors (optional) are the survey's views at the pixels no frame of the round sees
(`unseen.unseen_pixels`): there the reference is the site as the survey left it, so a
colour change that shows there is fading, and β weighs it against the round's evidence
(a Gaussian the round sees well carries almost nothing of those pixels, by their definition).
Solved by Jacobi-preconditioned conjugate gradients on the normal equations (per channel,
float64). A Gaussian that no training pixel sees has a zero right-hand side, so its
δ is exactly 0: nothing the round did not see can fade. The higher SH bands (view
dependence) stay as they are; the clamp of colours at 0 is ignored (it is exact while
the adapted colours stay ≥ 0).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch

from ..camera import Camera
from ..gaussians import C0, Gaussians
from ..render import blend_weights

log = logging.getLogger(__name__)


@dataclass
class ColorFit:
    """The result of `fit_colors`: the adapted Gaussians, the per-row RGB offsets δ
    (N×3, zero outside `rows`), the CG iterations run and the relative residual of the
    normal equations at the end."""

    gaussians: Gaussians
    delta: torch.Tensor
    iterations: int
    relative_residual: float


def _system(g: Gaussians, cols: torch.Tensor, targets: Sequence[torch.Tensor | None], cameras: Sequence[Camera],
            keep: Sequence[np.ndarray], min_weight: float, min_alpha: float, scale: float = 1.0):
    """Per view W (kept pixels × adapted Gaussians, CSR float64), its transpose and the
    residual I − R at the kept pixels (those of `keep` whose render has alpha ≥ min_alpha).
    One rasterisation per view: its blending weights give the render, its alpha and W.
    A target None means the render itself (residual 0: an anchor); `scale` multiplies W."""
    col_of = torch.full((len(g),), -1, dtype=torch.int64)
    col_of[cols] = torch.arange(len(cols))
    ones = torch.ones(len(g), 1, dtype=g.means.dtype)
    mats = []
    with torch.no_grad():
        for target, cam, k in zip(targets, cameras, keep):
            bw = blend_weights(g, cam)
            center = torch.as_tensor(cam.center, dtype=g.means.dtype)
            rgba = bw.render(torch.cat([g.colors(center), ones], 1).double()).reshape(-1, 4)
            kp = torch.from_numpy(np.ascontiguousarray(k, bool).reshape(-1)) & (rgba[:, 3] >= min_alpha)
            if not bool(kp.any()):
                continue
            c = col_of[bw.gaussian]
            use = kp[bw.pixel] & (c >= 0) & (bw.weight >= min_weight)
            rows_px = torch.nonzero(kp).squeeze(1)
            row_of = torch.full((kp.numel(),), -1, dtype=torch.int64)
            row_of[rows_px] = torch.arange(len(rows_px))
            r, cc, w = row_of[bw.pixel[use]], c[use], bw.weight[use].double() * scale
            # the triples come sorted by pixel, a Gaussian at most once per pixel: CSR rows as
            # they are, the transpose by a stable sort of the columns
            n_r, n_c = len(rows_px), len(cols)
            crow = torch.zeros(n_r + 1, dtype=torch.int64)
            crow[1:] = torch.cumsum(torch.bincount(r, minlength=n_r), 0)
            ot = torch.argsort(cc, stable=True)
            crow_t = torch.zeros(n_c + 1, dtype=torch.int64)
            crow_t[1:] = torch.cumsum(torch.bincount(cc, minlength=n_c), 0)
            warnings.filterwarnings("ignore", message="Sparse (CSR tensor support|invariant checks)")
            W = torch.sparse_csr_tensor(crow, cc, w, (n_r, n_c))
            WT = torch.sparse_csr_tensor(crow_t, r[ot], w[ot], (n_c, n_r))
            residual = (torch.zeros(len(rows_px), 3, dtype=torch.float64) if target is None
                        else target.reshape(-1, 3).double()[rows_px] - rgba[rows_px, :3])
            mats.append((W, WT, residual))
    return mats


def fit_colors(g: Gaussians, rows: torch.Tensor, targets: Sequence[torch.Tensor], cameras: Sequence[Camera],
               keep: Sequence[np.ndarray], prior: float = 0.3, iterations: int = 40, min_weight: float = 1e-3,
               min_alpha: float = 0.5, tolerance: float = 1e-4,
               anchors: Sequence[tuple[Camera, np.ndarray]] = (), anchor_weight: float = 0.0) -> ColorFit:
    """Adapt the DC colour of `rows` (N bool) to `targets` (H×W×3 in [0, 1]) at the
    `keep` pixels (H×W bool per view, e.g. outside the dilated changes).

    prior: λ, in pixels of full weight: a Gaussian seen at fewer such pixels moves
    less than the least-squares fit would; iterations: CG steps at most (stops early at
    `tolerance` relative residual); min_weight: blending weights below it are ignored;
    min_alpha: pixels the scene covers less than this are left out (nothing there to
    recolour: uncovered background, the frame's border beyond the survey); anchors: (survey
    camera, H×W bool pixels the round never saw) whose render should not change, weighed by
    `anchor_weight` (β; 0: none)."""
    cols = torch.nonzero(rows.bool()).squeeze(1)
    zero = torch.zeros(len(g), 3)
    if len(cols) == 0 or iterations <= 0:
        return ColorFit(g, zero, 0, 0.0)
    mats = _system(g, cols, targets, cameras, keep, min_weight, min_alpha)
    if not mats:
        return ColorFit(g, zero, 0, 0.0)
    anchors = [(c, m) for c, m in anchors if m.any()]
    if anchor_weight > 0 and anchors:
        mats += _system(g, cols, [None] * len(anchors), [c for c, _ in anchors], [m for _, m in anchors],
                        min_weight, 0.0, float(anchor_weight) ** 0.5)
    n = len(cols)
    diag = torch.full((n,), float(prior), dtype=torch.float64)
    b = torch.zeros(n, 3, dtype=torch.float64)
    for w, wt, res in mats:
        diag.index_add_(0, w.col_indices(), w.values() ** 2)
        b += wt @ res

    def normal(x: torch.Tensor) -> torch.Tensor:
        y = prior * x
        for w, wt, _ in mats:
            y = y + wt @ (w @ x)
        return y

    inv = 1.0 / diag[:, None]
    x = torch.zeros_like(b)
    r = b.clone()
    z = inv * r
    p = z.clone()
    rz = (r * z).sum(0)
    b_norm = float(b.norm()) or 1.0
    k = 0
    for k in range(1, iterations + 1):
        ap = normal(p)
        alpha = rz / (p * ap).sum(0).clamp_min(1e-300)
        x += alpha * p
        r -= alpha * ap
        if float(r.norm()) / b_norm < tolerance:
            break
        z = inv * r
        rz_next = (r * z).sum(0)
        p = z + (rz_next / rz.clamp_min(1e-300)) * p
        rz = rz_next
    rel = float(r.norm()) / b_norm
    delta = zero.clone()
    delta[cols] = x.float()
    sh = g.sh.clone()
    sh[:, 0] += delta / C0
    log.info("update: colours of %d Gaussians fitted over %d views in %d CG steps (relative residual %.1e)",
             n, len(mats), k, rel)
    return ColorFit(replace(g, sh=sh), delta, k, rel)
