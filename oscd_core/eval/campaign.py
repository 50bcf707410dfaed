"""Multi-round campaign scores on a synthetic site (issue 11, "Multi-round campaigns").

`round_errors` says where a round's flagged pixels go (precision, recall, false positives on
earlier changes and on what earlier updates added: `added_regions`).

A round's GT masks mark only that round's changes (against the site as round k-1 left
it). A round whose reference was never updated also flags the changes of earlier
rounds again: the *stale-change rate* of round k is the share of its frames' pixels that
are flagged and lie on an earlier round's change only. Where an earlier change is seen
is approximated by the image hulls of its 3D boxes (before and after the change, from
the site's manifest) projected into round k's GT cameras, minus round k's own GT mask
(an over-estimate of the region near an occluder: a conservative rate). Where an earlier
change lies next to one of round k's own, a flag there is as likely the halo of the new
change as the old one flagged again: `far_from_changes` keeps the stale pixels farther than
`NEAR_SHARE` of the image's longer side (10 px at 320) from round k's GT changes, the
*far* stale rate.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera
from ..io import load_gt_masks, read_colmap_model
from ..synthetic.generate import load_manifest


def _fit(mask: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
    """A bool mask at `shape` (nearest-neighbour resize; None: all False)."""
    if mask is None:
        return np.zeros(shape, bool)
    m = np.asarray(mask, bool)
    if m.shape != shape:
        m = cv2.resize(m.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    return m


def _box_corners(box: Mapping) -> np.ndarray:
    lo, hi = np.asarray(box["min"], float), np.asarray(box["max"], float)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def box_hull(cam: Camera, box: Mapping) -> np.ndarray:
    """H×W bool: the convex hull of a 3D box's projected corners (empty when a corner is
    behind the camera)."""
    out = np.zeros((cam.height, cam.width), np.uint8)
    pts = _box_corners(box)
    depth = cam.to_camera(pts)[:, 2]
    if (depth <= 1e-6).any():
        return out.astype(bool)
    uv, _ = cam.project(pts)
    hull = cv2.convexHull(np.round(np.asarray(uv, np.float64) - 0.5).astype(np.int32))   # pixel centres at +0.5
    cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool)


def changes_hull(cam: Camera, changes: list[Mapping]) -> np.ndarray:
    """H×W bool: the union of the image hulls of the changes' 3D boxes (before and after)."""
    m = np.zeros((cam.height, cam.width), bool)
    for c in changes:
        for key in ("box_before", "box_after"):
            if c.get(key):
                m |= box_hull(cam, c[key])
    return m


def stale_regions(site: str | Path, k: int, kind: str | None = None) -> dict[str, np.ndarray]:
    """Per frame of round k (by stem): the pixels that only earlier rounds' changes cover
    (only those of one `kind` of change: added, removed, moved, surface)."""
    return stale_regions_by_kind(site, k, [kind])[kind]


def stale_regions_by_kind(site: str | Path, k: int, kinds: list[str | None] | None = None
                          ) -> dict[str | None, dict[str, np.ndarray]]:
    """`stale_regions` for each of `kinds` (None in the list: every kind; default: each
    kind of the earlier rounds' changes), reading the round's model and GT masks once."""
    site = Path(site)
    manifest = load_manifest(site)
    rnd = next(r for r in manifest["rounds"] if r["round"] == k)
    model = read_colmap_model(site / rnd["inference_dir"] / "sparse_gt")
    gt = load_gt_masks(site / rnd["gt_mask_dir"])
    earlier = [c for c in manifest["changes"] if c["round"] < k]
    if kinds is None:
        kinds = sorted({c["kind"] for c in earlier})
    out: dict[str | None, dict[str, np.ndarray]] = {kind: {} for kind in kinds}
    for name, cam in model.cameras.items():
        stem = Path(name).stem
        g = gt.get(stem)
        if g is not None:
            g = _fit(g, (cam.height, cam.width))
        for kind in kinds:
            m = changes_hull(cam, [c for c in earlier if kind is None or c["kind"] == kind])
            if g is not None:
                m &= ~g
            out[kind][stem] = m
    return out


NEAR_SHARE = 1.0 / 32


def far_from_changes(regions: Mapping[str, np.ndarray], gt: Mapping[str, np.ndarray],
                     near_share: float = NEAR_SHARE) -> dict[str, np.ndarray]:
    """Per frame: the pixels of `regions` farther than `near_share` × the longer image side
    from the frame's own GT change (`gt`, by stem; a frame without GT keeps its region)."""
    out = {}
    for name, region in regions.items():
        g = _fit(gt.get(name), region.shape)
        if not g.any():
            out[name] = region
            continue
        dist = cv2.distanceTransform((~g).astype(np.uint8), cv2.DIST_L2, 5)
        out[name] = region & (dist > near_share * max(region.shape))
    return out


def stale_change_rate(masks: Mapping[str, np.ndarray], stale: Mapping[str, np.ndarray]) -> float:
    """Share of all pixels of the frames in `stale` that `masks` flag inside the stale regions."""
    flagged = total = 0
    for name, region in stale.items():
        total += region.size
        flagged += int((_fit(masks.get(name), region.shape) & region).sum())
    return flagged / total if total else 0.0


def stale_change_rate_by_kind(masks: Mapping[str, np.ndarray], site: str | Path, k: int) -> dict[str, float]:
    """`stale_change_rate` of round k per kind of the earlier rounds' changes (the kinds'
    regions overlap where their objects do)."""
    return {kind: stale_change_rate(masks, regions) for kind, regions in stale_regions_by_kind(site, k).items()}


def added_regions(site: str | Path, k: int, splat, survey_ids) -> dict[str, np.ndarray]:
    """Per frame of round k (by stem): the pixels that `splat` (the site as round k-1 left it)
    renders (alpha > 0.5) with more than half of its weight from Gaussians an update added
    (ids not among `survey_ids`), at the frame's GT camera and GT mask size."""
    import torch

    from ..render import rasterize

    site = Path(site)
    rnd = next(r for r in load_manifest(site)["rounds"] if r["round"] == k)
    model = read_colmap_model(site / rnd["inference_dir"] / "sparse_gt")
    gt = load_gt_masks(site / rnd["gt_mask_dir"])
    added = torch.from_numpy(~np.isin(splat.ids.numpy(), np.asarray(survey_ids))).float()[:, None]
    out = {}
    with torch.no_grad():
        for name, cam in model.cameras.items():
            stem = Path(name).stem
            g = gt.get(stem)
            if g is not None and g.shape != (cam.height, cam.width):
                cam = cam.resized(g.shape[1], g.shape[0])
            r = rasterize(splat, cam, override_color=added, backend="numba")
            alpha = r.alpha.reshape(cam.height, cam.width)
            share = r.color[..., 0].reshape(cam.height, cam.width) / alpha.clamp_min(1e-6)
            out[stem] = ((alpha > 0.5) & (share > 0.5)).numpy()
    return out


def round_errors(masks: Mapping[str, np.ndarray], gt: Mapping[str, np.ndarray],
                 stale: Mapping[str, np.ndarray] | None = None,
                 added: Mapping[str, np.ndarray] | None = None) -> dict[str, float | None]:
    """Where a round's flagged pixels go, pooled over its frames (at the GT masks' size):
    precision, recall, false positives as a share of all pixels, and the shares of all pixels
    that are false positives inside the `stale` regions and on pixels the `added` maps mark
    (rendered mostly by Gaussians an earlier update added), with the share those maps cover."""
    tp = fp = fn = n = fp_stale = fp_added = area_added = 0
    for name, g in gt.items():
        g = np.asarray(g, bool)
        m = _fit(masks.get(name), g.shape)
        f = m & ~g
        tp, fp, fn, n = tp + int((m & g).sum()), fp + int(f.sum()), fn + int((~m & g).sum()), n + g.size
        if stale is not None:
            fp_stale += int((f & _fit(stale.get(name), g.shape)).sum())
        if added is not None:
            a = _fit(added.get(name), g.shape)
            fp_added += int((f & a).sum())
            area_added += int(a.sum())
    share = lambda x: x / n if n else 0.0  # noqa: E731
    return {"precision": tp / (tp + fp) if tp + fp else None, "recall": tp / (tp + fn) if tp + fn else None,
            "fp_rate": share(fp), "fp_stale": share(fp_stale) if stale is not None else None,
            "fp_added": share(fp_added) if added is not None else None,
            "added_area": share(area_added) if added is not None else None}
