"""Object segments (`change.segments.reference_segments`) of a campaign store's splat after each round,
computed the code's way and by variants: `core:N` density-core linkage (only Gaussians with ≥ N neighbours
within the link distance link, the others join the nearest such one within it), `opacity:T` only Gaussians
of opacity ≥ T. Prints the segments, the share of the Gaussians in them and how many of those an update added.

    python seg_variants.py STORE K [core:N | opacity:T ...]
"""
import sys

import numpy as np
import torch
from scipy.spatial import cKDTree

import oscd_core.change.segments as S
from oscd_core.gaussians import Gaussians, single_linkage


def subset(g, keep):
    k = torch.from_numpy(keep)
    return Gaussians(g.means[k], g.log_scales[k], g.quats[k], g.opacity_logits[k], g.sh[k], g.ids[k])


def core_components(min_pts):
    """A `segments._components` whose single linkage joins only density-core points (DBSCAN-like)."""
    def components(pts, cameras, eps, min_gaussians, max_share):
        idx = np.flatnonzero(S.off_floor(pts, cameras, eps))
        p = pts[idx]
        core = cKDTree(p).query_ball_point(p, eps, return_length=True) - 1 >= min_pts
        lab = np.full(len(p), -1, np.int64)
        lab[core] = single_linkage(p[core], eps)
        if (~core).any() and core.any():
            d, j = cKDTree(p[core]).query(p[~core], distance_upper_bound=eps)
            ok = np.isfinite(d)
            sub = np.full((~core).sum(), -1, np.int64)
            sub[ok] = lab[core][j[ok]]
            lab[~core] = sub
        out = np.full(len(pts), -1, np.int64)
        has = lab >= 0
        if has.any():
            size = np.bincount(lab[has])
            good = has.copy()
            good[has] = ((size >= min_gaussians) & (size <= max_share * len(pts)))[lab[has]]
            out[idx[good]] = lab[good]
        return out
    return components


def segments(mode, g, cams, reference_segments=S.reference_segments, survey_ids=None):
    """`reference_segments` of `g` by variant `mode` ("code", "core:N", "opacity:T", "gen": the survey's
    Gaussians (`survey_ids`) and the others apart)."""
    kind, _, arg = mode.partition(":")
    if kind == "gen":
        new = ~np.isin(g.ids.numpy(), survey_ids)
        out = np.full(len(new), -1, np.int32)
        s0 = reference_segments(subset(g, ~new), cams)
        out[~new] = s0
        if new.any():
            s1 = reference_segments(subset(g, new), cams)
            out[new] = np.where(s1 >= 0, s1 + s0.max() + 1, -1)
        return out
    if kind == "opacity":
        keep = torch.sigmoid(g.opacity_logits.detach()).numpy().ravel() >= float(arg)
        out = np.full(len(keep), -1, np.int32)
        out[keep] = reference_segments(subset(g, keep), cams)
        return out
    orig = S._components
    S._components = core_components(int(arg)) if kind == "core" else orig
    try:
        return reference_segments(g, cams)
    finally:
        S._components = orig


if __name__ == "__main__":
    from oscd_core.pose import PoseIndex
    from storage import CampaignStore

    store, k = sys.argv[1], int(sys.argv[2])
    site = CampaignStore(store).site("bench-site")
    arrays, _ = site.view(round=0).pose_index()
    cams = list(PoseIndex.from_arrays(arrays).cameras().values())
    survey_ids = site.reference_splat(round=0).ids.numpy()
    for r in range(k + 1):
        g = site.reference_splat(round=r)
        new = ~np.isin(g.ids.numpy(), survey_ids)
        for mode in ["code"] + sys.argv[3:]:
            s = segments(mode, g, cams, survey_ids=survey_ids)
            print(f"round {r} {mode}: segments {s.max() + 1} share {(s >= 0).mean():.3f} new in segments "
                  f"{((s >= 0) & new).sum()}", flush=True)
