"""New geometry where something appeared (METHOD.md §5, step 3's initialisation).

Seed points for the new Gaussians from the changed pixels' 3D positions, with the
round's poses known: XFeat matches between pairs of localised frames, both ends inside
the dilated masks, triangulated (`oscd_core.pose.triangulate_multiview`) and checked by
reprojection, depth and parallax; plus a space-carving fallback for texture-poor
changes: points along masked pixels' rays that fall inside the masks of (nearly) every
other view that sees them. Positions stay learnable in the selective reconstruction.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..camera import Camera
from ..features import FeatureConfig, get_extractor, mutual_nn_matches
from ..pose import triangulate_multiview
from .config import UpdateConfig

log = logging.getLogger(__name__)


@dataclass
class SeedPoints:
    """P×3 world points and P×3 colours in [0, 1]; `source` counts per method."""

    points: np.ndarray
    colors: np.ndarray
    source: dict

    def __len__(self) -> int:
        return len(self.points)


def _inside(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    c = np.clip(np.floor(xy[:, 0]).astype(int), 0, w - 1)
    r = np.clip(np.floor(xy[:, 1]).astype(int), 0, h - 1)
    return mask[r, c]


def _normalised(cam: Camera, xy: np.ndarray) -> np.ndarray:
    return np.stack([(xy[:, 0] - cam.cx) / cam.fx, (xy[:, 1] - cam.cy) / cam.fy], 1)


def _colors_at(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    c = np.clip(np.floor(xy[:, 0]).astype(int), 0, w - 1)
    r = np.clip(np.floor(xy[:, 1]).astype(int), 0, h - 1)
    return np.asarray(image[r, c], np.float32)


def triangulate_changed(images: Sequence[np.ndarray], cameras: Sequence[Camera], masks: Sequence[np.ndarray],
                        config: UpdateConfig) -> SeedPoints:
    """Two-view triangulation of XFeat matches whose both ends lie inside the masks."""
    extractor = get_extractor(FeatureConfig.preset(config.feature_preset).model_copy(
        update={"max_side": config.max_side}))
    feats = []
    for im, cam, m in zip(images, cameras, masks):
        if not m.any():
            feats.append(None)
            continue
        kp = extractor.detect(im)
        sx, sy = cam.width / kp.image_size[0], cam.height / kp.image_size[1]
        xy = kp.xy.astype(np.float64) * [sx, sy]
        sel = _inside(m, xy)
        feats.append((xy[sel], kp.descriptors[sel]) if sel.any() else None)
    pts, cols = [], []
    cos_par = np.cos(np.radians(config.min_parallax_deg))
    for i in range(len(images)):
        for j in range(i + 1, len(images)):
            if feats[i] is None or feats[j] is None:
                continue
            a, b, _ = mutual_nn_matches(feats[i][1], feats[j][1], config.min_cossim)
            if len(a) == 0:
                continue
            xa, xb = feats[i][0][a], feats[j][0][b]
            ci, cj = cameras[i], cameras[j]
            xn = np.stack([_normalised(ci, xa), _normalised(cj, xb)], 1)
            P = np.stack([np.concatenate([c.R, c.t[:, None]], 1) for c in (ci, cj)])
            X, finite = triangulate_multiview(xn, np.broadcast_to(P, (len(a), 2, 3, 4)))
            ok = finite.copy()
            for cam, x in ((ci, xa), (cj, xb)):
                uv, z = cam.project(X)
                ok &= (z > 0) & (np.linalg.norm(uv - x, axis=1) < config.max_reproj_px)
            ra = X - ci.center
            rb = X - cj.center
            cosang = (ra * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
            ok &= cosang <= cos_par
            if ok.any():
                pts.append(X[ok])
                cols.append(0.5 * (_colors_at(images[i], xa[ok]) + _colors_at(images[j], xb[ok])))
    if not pts:
        return SeedPoints(np.zeros((0, 3)), np.zeros((0, 3), np.float32), {"triangulated": 0})
    P, C = np.concatenate(pts), np.concatenate(cols)
    return SeedPoints(P, C, {"triangulated": len(P)})


def carve_changed(images: Sequence[np.ndarray], cameras: Sequence[Camera], masks: Sequence[np.ndarray],
                  ref_depths: Sequence[np.ndarray], config: UpdateConfig, rng: np.random.Generator) -> SeedPoints:
    """Space carving of the masks: points on masked rays (depths 0.2–2× the reference
    surface's) that land inside the masks of ≥ `carve_min_fraction` of the other views
    whose image they fall in (at least one).

    `carve_photo` (a colour difference, None: off): per ray only the one depth whose colour
    agrees best with the other views that see it inside their masks (the mean absolute
    difference of 3×3-blurred colours, from at least two views), kept when below it: the
    surface the changed pixels show (the ground a removed object revealed, the front of an
    added one) instead of the masks' whole visual hull, whose inside no view sees."""
    import cv2

    pts, cols = [], []
    factors = np.geomspace(0.2, 2.0, config.carve_depths)
    photo = config.carve_photo
    smooth = [cv2.blur(np.asarray(im, np.float32), (3, 3)) for im in images] if photo is not None else None
    for i, (im, cam, m, dref) in enumerate(zip(images, cameras, masks, ref_depths)):
        rows, colsi = np.nonzero(m)
        if rows.size == 0:
            continue
        pick = rng.choice(rows.size, size=min(config.carve_samples, rows.size), replace=False)
        r, c = rows[pick], colsi[pick]
        d = dref[r, c]
        valid = d[np.isfinite(d) & (d > 0)]
        fallback = float(np.median(valid)) if valid.size else 1.0
        d = np.where(np.isfinite(d) & (d > 0), d, fallback)
        z = d[:, None] * factors[None]                                   # S×D
        xc = np.stack([((c + 0.5 - cam.cx) / cam.fx)[:, None] * z, ((r + 0.5 - cam.cy) / cam.fy)[:, None] * z, z], -1)
        X = (xc.reshape(-1, 3) - cam.t) @ cam.R
        sees = np.zeros(len(X), int)
        votes = np.zeros(len(X), int)
        diff = np.zeros(len(X))
        own = np.repeat(smooth[i][r, c], config.carve_depths, axis=0) if photo is not None else None
        for j, (cj, mj) in enumerate(zip(cameras, masks)):
            if j == i:
                continue
            uv, zj = cj.project(X)
            inframe = (zj > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cj.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cj.height)
            uv = np.where(inframe[:, None], uv, 0.0)
            inside = inframe & _inside(mj, uv)
            sees += inframe
            votes += inside
            if photo is not None:
                diff += inside * np.abs(_colors_at(smooth[j], uv) - own).mean(1)
        ok = (sees >= 1) & (votes >= config.carve_min_fraction * np.maximum(sees, 1))
        if photo is not None:      # one depth per ray: the most photo-consistent, if consistent enough
            score = np.where(ok & (votes >= 2), diff / np.maximum(votes, 1), np.inf).reshape(-1, config.carve_depths)
            keep = np.zeros_like(score, bool)
            keep[np.arange(len(score)), np.argmin(score, 1)] = score.min(1) < photo
            ok = keep.reshape(-1)
        if ok.any():
            pts.append(X[ok])
            cols.append(np.repeat(im[r, c], config.carve_depths, axis=0)[ok].astype(np.float32))
    if not pts:
        return SeedPoints(np.zeros((0, 3)), np.zeros((0, 3), np.float32), {"carved": 0})
    P, C = np.concatenate(pts), np.concatenate(cols)
    return SeedPoints(P, C, {"carved": len(P)})


def seed_new_geometry(images: Sequence[np.ndarray], cameras: Sequence[Camera], masks: Sequence[np.ndarray],
                      ref_depths: Sequence[np.ndarray], config: UpdateConfig) -> SeedPoints:
    """Triangulated points first, carved points to fill up to `max_new_points`."""
    rng = np.random.default_rng(config.seed)
    tri = (triangulate_changed(images, cameras, masks, config) if config.triangulate
           else SeedPoints(np.zeros((0, 3)), np.zeros((0, 3), np.float32), {"triangulated": 0}))
    if len(tri) > config.max_new_points // 2:
        keep = np.sort(rng.choice(len(tri), config.max_new_points // 2, replace=False))
        tri = SeedPoints(tri.points[keep], tri.colors[keep], tri.source)
    carved = carve_changed(images, cameras, masks, ref_depths, config, rng)
    room = config.max_new_points - len(tri)
    if len(carved) > room:
        keep = np.sort(rng.choice(len(carved), room, replace=False))
        carved = SeedPoints(carved.points[keep], carved.colors[keep], carved.source)
    out = SeedPoints(np.concatenate([tri.points, carved.points]), np.concatenate([tri.colors, carved.colors]),
                     {"triangulated": len(tri), "carved": len(carved)})
    log.info("update: %d seed points (%d triangulated, %d carved)", len(out), len(tri), len(carved))
    return out
