"""Object segments of R_ref, and masks completed to whole objects (issue 13).

A change is object-level: an object that moved, went away or was repainted changed whole, and
the ground truth flags it whole, but the cues see only part of it. A moved table's top over its
own old place shows the same texture, shifted; a repaint that keeps the texture is, per frame,
a shadow. The reference knows what belongs together:
- segments: R_ref's Gaussians off the floor (`camera.floor_plane`, inliers within the link
  distance; off it: farther than half of it), linked by single linkage at the link distance
  `segment_link` × their typical spacing; a component of at least `segment_min_gaussians`
  and at most `segment_max_share` of the scene is one segment, everything else (the floor,
  walls and façades joined into one large component, specks) is none. A segment must also lie
  in such a component at the longer `segment_isolation_link`: an object stands apart from
  its surroundings, while a part of a façade, split off at the short link, joins the façade
  at the long one;
- a pixel belongs to the segment of its dominant Gaussian (the largest blending weight of the
  view, at least `segment_min_weight`);
- votes: over the views of the round so far, how many of a segment's pixels were flagged and
  how many it had; a segment flagged at ≥ `segment_fill` of its pixels is flagged whole.

Online, frame k's mask is completed by the votes of frames 1…k (its own included); refined
masks by the votes of every view's refined mask. The votes count the masks before completion,
so a completed region never votes for itself.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np

from ..camera import Camera, floor_plane
from ..gaussians import Gaussians, single_linkage, typical_spacing

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency
    njit = None

log = logging.getLogger(__name__)


def reference_segments(gaussians: Gaussians, cameras: Sequence[Camera] = (), link: float = 1.5,
                       isolation_link: float | None = 3.0, min_gaussians: int = 50,
                       max_share: float = 0.1) -> np.ndarray:
    """A segment per Gaussian of `gaussians` (int32, −1: none), as the module docstring says: the
    components at `link` × the typical spacing, of `min_gaussians` to `max_share` of the scene,
    that are also part of such a component at `isolation_link` (None: no such check; what lies in
    one must still hold `min_gaussians`). `cameras` give the up direction of the floor's search
    (without any, there is no floor and a floor joins whatever stands on it into one large
    component, which is no segment)."""
    pts = gaussians.means.detach().cpu().numpy().astype(np.float64)
    out = np.full(len(pts), -1, np.int32)
    if len(pts) < max(5, min_gaussians):
        return out
    spacing = typical_spacing(pts)
    labels = _components(pts, cameras, link * spacing, min_gaussians, max_share)
    if isolation_link is not None:
        labels[_components(pts, cameras, isolation_link * spacing, min_gaussians, max_share) < 0] = -1
        if (labels >= 0).any():           # what is left of a component must still be one
            size = np.bincount(labels[labels >= 0])
            labels[(labels >= 0) & (size[np.maximum(labels, 0)] < min_gaussians)] = -1
    keep = labels >= 0
    if keep.any():
        out[keep] = np.unique(labels[keep], return_inverse=True)[1]
    log.debug("segments: %d, holding %.1f %% of %d Gaussians", int(out.max()) + 1, 100 * keep.mean(), len(pts))
    return out


def segments_for(gaussians: Gaussians, cameras: Sequence[Camera], config) -> np.ndarray | None:
    """`reference_segments` with the settings of a `FusionConfig`; None when `segment_fill` is off."""
    if config.segment_fill is None:
        return None
    return reference_segments(gaussians, cameras, config.segment_link, config.segment_isolation_link,
                              config.segment_min_gaussians, config.segment_max_share)


def off_floor(pts: np.ndarray, cameras: Sequence[Camera], eps: float) -> np.ndarray:
    """The points off the floor (bool): farther than eps / 2 from the floor plane found with inliers
    within eps; every point when there are no cameras or no floor."""
    off = np.ones(len(pts), bool)
    if len(cameras):
        up, floor = floor_plane(cameras, pts, eps)
        if floor is not None:
            off = np.abs(pts @ up - floor) > 0.5 * eps
    return off


def _components(pts: np.ndarray, cameras: Sequence[Camera], eps: float, min_gaussians: int,
                max_share: float) -> np.ndarray:
    """Single-linkage components at `eps` of the points off the floor (`off_floor`) holding
    `min_gaussians` to `max_share` of the points; −1 elsewhere."""
    idx = np.flatnonzero(off_floor(pts, cameras, eps))
    labels = single_linkage(pts[idx], eps)
    size = np.bincount(labels)
    ok = (size >= min_gaussians) & (size <= max_share * len(pts))
    out = np.full(len(pts), -1, np.int64)
    out[idx[ok[labels]]] = labels[ok[labels]]
    return out


def _pixel_segments_py(crow, col, val, segments, min_weight):
    out = np.full(len(crow) - 1, -1, np.int32)
    for p in range(len(crow) - 1):
        a, b = crow[p], crow[p + 1]
        if b > a:
            k = a + int(np.argmax(val[a:b]))
            if val[k] >= min_weight:
                out[p] = segments[col[k]]
    return out


if njit is not None:
    @njit(cache=True, nogil=True)
    def _pixel_segments(crow, col, val, segments, min_weight):
        out = np.full(len(crow) - 1, -1, np.int32)
        for p in range(len(crow) - 1):
            best, arg = -1.0, -1
            for k in range(crow[p], crow[p + 1]):     # the first of equal weights, as np.argmax
                if val[k] > best:
                    best, arg = val[k], k
            if arg >= 0 and best >= min_weight:
                out[p] = segments[col[arg]]
        return out
else:  # pragma: no cover
    _pixel_segments = _pixel_segments_py


def pixel_segments(view, segments: np.ndarray, min_weight: float = 0.25, compiled: bool = True) -> np.ndarray:
    """The segment of each pixel of `view` (a `ChangeView`; H·W int32, −1: none): that of the
    pixel's dominant reference Gaussian, where its blending weight is at least `min_weight`."""
    f = _pixel_segments if compiled else _pixel_segments_py
    return f(view.crow.numpy(), view.col.numpy(), view.val.numpy(), segments, np.float32(min_weight))


class SegmentVotes:
    """Per segment: flagged and total pixels over the views counted so far."""

    def __init__(self, n_segments: int):
        self.flagged = np.zeros(n_segments, np.int64)
        self.total = np.zeros(n_segments, np.int64)

    def add(self, labels: np.ndarray, mask: np.ndarray) -> None:
        inside = labels >= 0
        lab, flat = labels[inside], mask.reshape(-1)[inside]
        self.total += np.bincount(lab, minlength=len(self.total))
        self.flagged += np.bincount(lab[flat], minlength=len(self.total))

    def whole(self, fill: float) -> np.ndarray:
        """Segments flagged at ≥ `fill` of their pixels (bool per segment)."""
        return (self.flagged > 0) & (self.flagged >= fill * self.total)


def complete(mask: np.ndarray, labels: np.ndarray, whole: np.ndarray) -> np.ndarray:
    """`mask` (H×W bool) with every pixel of the `whole` segments flagged."""
    if not whole.any():
        return mask
    add = np.zeros(labels.shape, bool)
    inside = labels >= 0
    add[inside] = whole[labels[inside]]
    return mask | add.reshape(mask.shape)
