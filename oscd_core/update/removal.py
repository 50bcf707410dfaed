"""Removal of reference Gaussians whose surface is gone (METHOD.md §5, step 2).

Two rules over the sparse blending weights of the reference at the round's views:
- `paper` (the official code): every Gaussian with a weight ≥ 1/255 at more than one
  changed pixel is removed, including the surfaces hidden behind an added object.
- `ours`: a view votes for removing a Gaussian when, at an eroded changed pixel, the
  Gaussian is front-most (weight accumulated in front of it < `dominant_fraction`) and
  not behind the new surface there (its depth ≤ (1 + tol) × the depth of the new
  Gaussians, where they are opaque): its surface was replaced or is now free space. A
  Gaussian hidden behind something new is kept. Removal needs ≥ `min_views` votes and
  ≥ `min_view_fraction` of the views in which the Gaussian is front-most anywhere.
  Rims: the same vote at the un-eroded masks removes a Gaussian when ≥ `min_views`
  and ≥ `rim_view_fraction` (a stricter share) of the views that see it vote.
  Remnants: a Gaussian front-most in no view of the round (e.g. the underside of a
  removed object), or with such evidence only at un-eroded changed pixels (the rim of a
  removed object, which erosion leaves out), goes when ≥ `remnant_fraction` of its `remnant_neighbours` nearest
  reference Gaussians are removed (`remnant_passes` rounds of this).
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
import torch

from ..camera import Camera
from ..gaussians import Gaussians
from ..render import blend_weights, rasterize
from .config import UpdateConfig

log = logging.getLogger(__name__)


def weight_in_front(pixel: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Per triple (sorted by pixel then depth): the weight accumulated at its pixel in front of it."""
    if len(weight) == 0:
        return weight.clone()
    cs = torch.cumsum(weight.double(), 0)
    first = torch.ones_like(pixel, dtype=torch.bool)
    first[1:] = pixel[1:] != pixel[:-1]
    seg = torch.cumsum(first.long(), 0) - 1
    base = (cs - weight.double())[first]
    return (cs - weight.double() - base[seg]).float()


def _camera_depth(g: Gaussians, cam: Camera) -> torch.Tensor:
    R = torch.as_tensor(cam.R, dtype=torch.float32)
    t = torch.as_tensor(cam.t, dtype=torch.float32)
    return (g.means.detach() @ R.T + t)[:, 2]


def new_surface_depth(new: Gaussians, cam: Camera, config: UpdateConfig) -> torch.Tensor:
    """H×W depth of the new Gaussians' surface (NaN where they are not opaque enough)."""
    if len(new) == 0:
        return torch.full((cam.height, cam.width), float("nan"))
    with torch.no_grad():
        out = rasterize(new, cam, backend=config.backend)
    d = out.depth / out.alpha.clamp_min(1e-6)
    return torch.where(out.alpha >= config.new_alpha_min, d, torch.full_like(d, float("nan")))


def removal_votes(reference: Gaussians, new: Gaussians, cameras: Sequence[Camera], masks: Sequence[np.ndarray],
                  config: UpdateConfig, raw_masks: Sequence[np.ndarray] | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(views voting removal, views in which the Gaussian is front-most anywhere, views
    voting at the un-eroded `raw_masks`) per reference Gaussian, by the `ours` rule; for
    `paper`, (changed pixels with weight ≥ min_weight summed over the views, the same
    count over all pixels, zeros)."""
    n = len(reference)
    votes = torch.zeros(n, dtype=torch.int64)
    sees = torch.zeros(n, dtype=torch.int64)
    weak = torch.zeros(n, dtype=torch.int64)
    raw_masks = masks if raw_masks is None else raw_masks
    for cam, mask, raw in zip(cameras, masks, raw_masks):
        m = torch.from_numpy(np.ascontiguousarray(mask, bool).reshape(-1))
        mr = torch.from_numpy(np.ascontiguousarray(raw, bool).reshape(-1))
        bw = blend_weights(reference, cam, min_weight=0.0)
        strong = bw.weight >= config.removal_min_weight
        changed = m[bw.pixel] & strong
        if config.removal_rule == "paper":
            votes += torch.bincount(bw.gaussian[changed], minlength=n)
            sees += torch.bincount(bw.gaussian[strong], minlength=n)
            continue
        front = weight_in_front(bw.pixel, bw.weight) < config.dominant_fraction
        seen = torch.zeros(n, dtype=torch.bool)
        seen[bw.gaussian[strong & front]] = True
        sees += seen
        changed_raw = mr[bw.pixel] & strong
        if not bool(changed_raw.any()):
            continue
        d_new = new_surface_depth(new, cam, config).reshape(-1)[bw.pixel]
        z = _camera_depth(reference, cam)[bw.gaussian]
        gone = front & torch.isfinite(d_new) & (z <= d_new * (1 + config.depth_tolerance))
        votes += torch.bincount(bw.gaussian[gone & changed], minlength=n) >= config.min_pixels_per_view
        weak += torch.bincount(bw.gaussian[gone & changed_raw], minlength=n) >= 1
    return votes, sees, weak


def select_removed(reference: Gaussians, new: Gaussians, cameras: Sequence[Camera], masks: Sequence[np.ndarray],
                   config: UpdateConfig, raw_masks: Sequence[np.ndarray] | None = None) -> torch.Tensor:
    """N bool: the reference Gaussians to remove (masks: the eroded changed pixels;
    raw_masks: the refined masks before erosion, evidence of the remnant rule)."""
    votes, sees, weak = removal_votes(reference, new, cameras, masks, config, raw_masks)
    if config.removal_rule == "paper":
        removed = votes >= config.paper_min_pixels
    else:
        removed = (votes >= config.min_views) & (votes.float() >= config.min_view_fraction * sees.float())
        removed |= (weak >= config.min_views) & (weak.float() >= config.rim_view_fraction * sees.float())
        removed |= remnants(reference.means, removed, (sees == 0) | (weak > 0), config)
    log.info("update: %s rule removes %d of %d reference Gaussians", config.removal_rule, int(removed.sum()),
             len(reference))
    return removed


def remnants(means: torch.Tensor, removed: torch.Tensor, unseen: torch.Tensor, config: UpdateConfig) -> torch.Tensor:
    """N bool: candidate (`unseen`) Gaussians most of whose nearest neighbours are removed."""
    from scipy.spatial import cKDTree

    out = torch.zeros_like(removed)
    if not bool(removed.any()) or not bool(unseen.any()) or config.remnant_passes <= 0:
        return out
    pts = means.detach().numpy().astype(np.float64)
    k = min(config.remnant_neighbours + 1, len(pts))
    cand = np.flatnonzero(unseen.numpy())
    _, nb = cKDTree(pts).query(pts[cand], k=k)
    nb = nb[:, 1:]
    gone = removed.numpy().copy()
    for _ in range(config.remnant_passes):
        frac = gone[nb].mean(1)
        new = cand[(frac >= config.remnant_fraction) & ~gone[cand]]
        if len(new) == 0:
            break
        gone[new] = True
        out[torch.from_numpy(new)] = True
    return out
