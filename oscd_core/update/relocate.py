"""Moved objects keep their surveyed shape (issue 11, between steps 4 and 5).

A moved object shows up in a round twice: at its old place the removal rule deletes its
reference Gaussians, and at its new place the selective reconstruction rebuilds it from the
round's frames, which see it from one path only (from another path the rebuilt object looks
smeared). Here a cluster of removed reference Gaussians that fits what the round rebuilt by a
rigid motion replaces the new Gaussians it covers, moved (`Gaussians.transformed`), with fresh
ids, so it looks from every side as the survey saw it.

- Clusters: single linkage of the removed Gaussians off the floor (the reference's dominant plane
  facing up) at `relocate_link` × the reference's spacing; each grows by the kept Gaussians of the
  same object the removal rule could not vote for (far sides no frame saw, rims).
- Fit, per cluster: trimmed ICP in position and colour onto the new Gaussians near each start
  (the centroids of the new clusters within `relocate_max_shift` object radii), over a turn about the scene's
  up direction (the floor's normal) and a level translation, from twelve starting turns.
- Check, for the `relocate_candidates` fits of lowest RMS: the L1 to the round's frames over the
  pixels the moved cluster or the rebuilt Gaussians it replaces cover inside the update's
  targets, for the scene with the moved cluster, with the rebuilt object, and with neither. The
  moved cluster must explain at least `relocate_min_explained` of the rebuilt object's gain over
  neither (the rebuilt one was trained on these frames; a wrong motion explains less than
  nothing); the best such fit is taken.

Off in every preset (`UpdateConfig.relocate_moved`): on three 3-round dev campaigns it found the
moves but left round 3's F1 and stale rate where they were (README, "Scene update", session 16).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..camera import Camera, floor_plane, rotation_angle_deg, similarity_align
from ..gaussians import Gaussians, sh_to_rgb, single_linkage, typical_spacing
from ..render import rasterize
from .config import UpdateConfig
from .optimise import changed_region

log = logging.getLogger(__name__)


@dataclass
class Relocation:
    """One candidate move: the object's Gaussians (the removed cluster grown), the new Gaussians
    near the fit's start, the motion x → R x + t, the fit's RMS and the check's L1 values."""

    removed: int
    new: int
    rotation: np.ndarray
    translation: np.ndarray
    rms: float
    centre: np.ndarray          # the removed cluster's centroid: its shift is R·centre + t − centre
    l1_moved: float = float("nan")
    l1_rebuilt: float = float("nan")
    l1_without: float = float("nan")
    explained: float = float("nan")
    accepted: bool = False

    def record(self) -> dict:
        """JSON-ready: turn in degrees, the removed cluster's centroid shift, the check's values."""
        def num(v: float, digits: int):
            return round(float(v), digits) if np.isfinite(v) else None

        turn = rotation_angle_deg(self.rotation)
        shift = self.rotation @ self.centre + self.translation - self.centre
        return {"removed": self.removed, "new": self.new, "turn_deg": round(turn, 2),
                "shift": [round(float(v), 4) for v in shift], "rms": num(self.rms, 5),
                "explained": num(self.explained, 3), "l1_moved": num(self.l1_moved, 5),
                "l1_rebuilt": num(self.l1_rebuilt, 5), "l1_without": num(self.l1_without, 5),
                "accepted": self.accepted}


def _turn(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _yaw_align(src: np.ndarray, dst: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The turn about `up` and the level translation (⟂ up: a moved object stays on its floor)
    minimising |R·src + t − dst|² (closed form)."""
    cs, cd = src.mean(0), dst.mean(0)
    a, b = src - cs, dst - cd
    e1 = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    ax, ay, bx, by = a @ e1, a @ e2, b @ e1, b @ e2
    R = _turn(up, float(np.arctan2((ax * by - ay * bx).sum(), (ax * bx + ay * by).sum())))
    t = cd - R @ cs
    return R, t - (t @ up) * up       # a turn about `up` keeps heights: the shift stays level too


def fit_rigid(source: np.ndarray, target: np.ndarray, up: np.ndarray, start: np.ndarray,
              source_colors: np.ndarray | None = None, target_colors: np.ndarray | None = None,
              colour_weight: float = 0.0, turns: int = 12, iterations: int = 20,
              keep: float = 0.6) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """A turn about `up` and a level translation (R, t) with R·source + t ≈ target, for a complete
    source (the surveyed object) and a partial, cluttered target (what the round rebuilt around it):
    trimmed ICP, each moved source point to its nearest target point in position and colour
    (colour differences × `colour_weight`, so the object's texture tells it from the floor and its
    neighbours), the closest `keep` share (sides the round did not see drop out), started from
    `turns` turns with the source centroid at `start`. Returns (R, t, trimmed RMS distance) of every
    start, lowest RMS first."""
    src = np.asarray(source, np.float64)
    dst = np.asarray(target, np.float64)
    sc = np.zeros((len(src), 0)) if source_colors is None else colour_weight * np.asarray(source_colors, np.float64)
    tc = np.zeros((len(dst), 0)) if target_colors is None else colour_weight * np.asarray(target_colors, np.float64)
    tree = cKDTree(np.hstack([dst, tc]))
    centre = src.mean(0)
    fits = []
    for k in range(turns):
        R = _turn(up, 2 * np.pi * k / turns)
        t = np.asarray(start) - R @ centre
        t = t - (t @ up) * up
        rms = np.inf
        for _ in range(iterations):
            d, j = tree.query(np.hstack([src @ R.T + t, sc]))
            sel = d <= np.quantile(d, keep)
            new_rms = float(np.sqrt(np.mean(d[sel] ** 2)))
            R, t = _yaw_align(src[sel], dst[j[sel]], up)
            if abs(rms - new_rms) < 1e-4 * max(new_rms, 1e-12):
                break
            rms = new_rms
        d, _ = tree.query(np.hstack([src @ R.T + t, sc]))
        fits.append((R, t, float(np.sqrt(np.mean(np.sort(d)[: max(1, int(keep * len(d)))] ** 2)))))
    return sorted(fits, key=lambda f: f[2])


def _sample(n: int, at_most: int) -> np.ndarray:
    """Indices of at most `at_most` of n items, evenly drawn (seeded)."""
    return np.arange(n) if n <= at_most else np.sort(np.random.default_rng(0).choice(n, at_most, replace=False))


def _clusters(points: np.ndarray, eps: float, min_size: int) -> list[np.ndarray]:
    labels = single_linkage(points, eps)
    out = [np.flatnonzero(labels == c) for c in range(int(labels.max()) + 1)] if len(labels) else []
    return sorted([c for c in out if len(c) >= min_size], key=len, reverse=True)


def _whole_object(points: np.ndarray, rows: np.ndarray, kept: np.ndarray, unseen: np.ndarray,
                  eps: float, tree: cKDTree) -> np.ndarray:
    """The removed cluster `rows` and the kept Gaussians of the same object the removal rule could
    not vote for: those no frame of the round sees that link to it (single linkage at eps, within
    3 cluster radii: its far sides), then those with most of their 8 nearest neighbours in it (its
    rims). They move with it."""
    ball = np.linalg.norm(points - points[rows].mean(0), axis=1) <= 3 * _radius(points[rows]) + eps
    near = np.flatnonzero(kept & unseen & ball)
    if len(near):
        labels = single_linkage(points[np.concatenate([rows, near])], eps)
        rows = np.concatenate([rows, near[np.isin(labels[len(rows):], labels[:len(rows)])]])
    inside = np.zeros(len(points), bool)
    inside[rows] = True
    for _ in range(4):
        cand = np.flatnonzero(kept & ~inside & ball)
        if len(cand) == 0:
            break
        _, nn = tree.query(points[cand], k=9)
        grow = cand[inside[nn[:, 1:]].mean(1) >= 0.5]
        if len(grow) == 0:
            break
        inside[grow] = True
    return np.flatnonzero(inside)


def _radius(points: np.ndarray) -> float:
    return float(np.sqrt(((points - points.mean(0)) ** 2).sum(1).mean()))


def _l1(scenes: Sequence[Gaussians | torch.Tensor], parts: Sequence[Gaussians], images, cameras, targets, frames,
        backend) -> tuple[list[float], int]:
    """Per scene: the mean L1 to the frames over the pixels (inside the targets) that any of `parts`
    covers with alpha > 0.5. A scene is a Gaussian set or, per frame, its render (a list)."""
    sums = np.zeros(len(scenes))
    count = 0
    with torch.no_grad():
        for k, i in enumerate(frames):
            cover = torch.zeros(cameras[i].height, cameras[i].width, dtype=torch.bool)
            for p in parts:
                if len(p):
                    cover |= rasterize(p, cameras[i], backend=backend).alpha > 0.5
            cover &= torch.as_tensor(targets[i])
            n = int(cover.sum())
            if n == 0:
                continue
            for s, g in enumerate(scenes):
                color = g[k] if isinstance(g, list) else rasterize(g, cameras[i], backend=backend).color.clamp(0, 1)
                sums[s] += float((color - images[i]).abs().mean(-1)[cover].sum())
            count += n
    return list(sums / max(count, 1)), count


def _new_side(new: Gaussians, up: np.ndarray, floor: float | None, eps: float, n_min: int):
    """The new Gaussians' points and colours, which of them lie off the floor, and the centroids of
    their clusters off the floor (the fit's starts)."""
    pts = new.means.detach().cpu().numpy().astype(np.float64)
    rgb = sh_to_rgb(new.sh[:, 0]).clamp(0, 1).detach().cpu().numpy()
    off = np.ones(len(pts), bool) if floor is None else np.abs(pts @ up - floor) > 0.5 * eps
    return pts, rgb, off, [pts[off][c].mean(0) for c in _clusters(pts[off], eps, n_min)]


def _renders(g: Gaussians, cameras, frames, backend) -> list[torch.Tensor]:
    with torch.no_grad():
        return [rasterize(g, cameras[i], backend=backend).color.clamp(0, 1) for i in frames]


def relocate_moved(reference: Gaussians, removed: torch.Tensor, new: Gaussians, images: Sequence[torch.Tensor],
                   cameras: Sequence[Camera], targets: Sequence[np.ndarray], config: UpdateConfig,
                   next_id: int) -> tuple[Gaussians, torch.Tensor, list[Relocation], np.ndarray, int]:
    """Replace rebuilt moved objects by their surveyed Gaussians, moved (module docstring).

    reference: the reference (colours fitted); removed: its rows the removal rule deletes; new: the
    selective reconstruction's Gaussians. Returns the new set (moved clusters with fresh ids from
    `next_id`, the new Gaussians they cover dropped), the removed rows (plus the unseen sides of
    moved objects), every candidate tried, the moved clusters' ids and the next free id."""
    none = (new, removed, [], np.zeros(0, np.int64), next_id)
    n_min = config.relocate_min_gaussians
    if not config.relocate_moved or int(removed.sum()) < n_min or len(new) < n_min:
        return none
    ref_pts = reference.means.detach().cpu().numpy().astype(np.float64)
    spacing = typical_spacing(ref_pts) if len(ref_pts) >= 5 else 1.0
    eps = config.relocate_link * (spacing or 1.0)
    up, floor = floor_plane(cameras, ref_pts, eps)
    on_floor = np.zeros(len(ref_pts), bool) if floor is None else np.abs(ref_pts @ up - floor) <= 0.5 * eps
    gone = np.flatnonzero(removed.cpu().numpy() & ~on_floor)          # the floor does not move
    moved_from = [gone[c] for c in _clusters(ref_pts[gone], eps, n_min)]
    if not moved_from:
        return none
    ref_rgb = sh_to_rgb(reference.sh[:, 0]).clamp(0, 1).detach().cpu().numpy()
    frames = [i for i, t in enumerate(targets) if t.any()]
    if len(frames) > config.relocate_check_frames:
        frames = [frames[int(k)] for k in np.linspace(0, len(frames) - 1, config.relocate_check_frames).round()]
    seen = changed_region(reference, cameras, None, config.active_min_weight).numpy()
    ref_tree = cKDTree(ref_pts)
    removed = removed.clone()
    tried: list[Relocation] = []
    rebuilt = new_side = None           # both stand until a move changes the new Gaussians
    moved_ids: list[np.ndarray] = []
    for rows in moved_from:
        rows = _whole_object(ref_pts, rows, ~removed.numpy() & ~on_floor, ~seen, eps, ref_tree)
        if new_side is None:
            new_side = _new_side(new, up, floor, eps, n_min)
        new_pts, new_rgb, off, centroids = new_side
        src = ref_pts[rows]
        centre, radius = src.mean(0), _radius(src)
        fits = []
        for start in centroids + [centre]:
            if np.linalg.norm(start - centre) > (config.relocate_max_shift + 1) * radius + eps:
                continue
            near = off & (np.linalg.norm(new_pts - start, axis=1) <= 2 * radius + eps)
            if near.sum() < 0.25 * len(rows):
                continue
            a, b = _sample(len(src), config.relocate_fit_points), np.flatnonzero(near)
            b = b[_sample(len(b), 2 * config.relocate_fit_points)]
            distinct: list[np.ndarray] = []
            for R, t, rms in fit_rigid(src[a], new_pts[b], up, start, ref_rgb[rows][a], new_rgb[b],
                                       eps / config.relocate_colour_scale):
                turn = rotation_angle_deg(R)
                shift = np.linalg.norm(R @ centre + t - centre)
                if (shift < eps and turn < 5) or shift > config.relocate_max_shift * radius + eps:
                    continue        # no move (not a moved object), or farther than an object is moved
                if any(rotation_angle_deg(R, q) < 10 for q in distinct):
                    continue
                distinct.append(R)
                fits.append(Relocation(len(rows), int(near.sum()), R, t, rms, centre))
                if len(distinct) == 2:      # the two best distinct turns per start
                    break
        if not fits:
            continue
        chosen = None
        gone_now = removed.clone()
        gone_now[torch.as_tensor(rows)] = True
        others = reference.select(~gone_now)          # the reference without the whole object
        for cand in sorted(fits, key=lambda f: f.rms)[: config.relocate_candidates]:
            moved = reference.select(torch.as_tensor(rows)).transformed(cand.rotation, cand.translation)
            d, _ = cKDTree(moved.means.numpy().astype(np.float64)).query(new_pts)
            covered = torch.as_tensor(d <= eps)
            rest = new.select(~covered)
            if rebuilt is None:                  # the scene as the round rebuilt it, until a move changes it
                rebuilt = _renders(Gaussians.concat([reference.select(~removed), new]), cameras, frames,
                                   config.backend)
            (cand.l1_moved, cand.l1_rebuilt, cand.l1_without), n_px = _l1(
                [Gaussians.concat([others, rest, moved]), rebuilt, Gaussians.concat([others, rest])],
                [moved, new.select(covered)], images, cameras, targets, frames, config.backend)
            gain = cand.l1_without - cand.l1_rebuilt
            cand.explained = (cand.l1_without - cand.l1_moved) / gain if n_px > 0 and gain > 0 else float("-inf")
            tried.append(cand)
            log.debug("update: moved-object candidate, %d removed → %d new, %.0f° turn, shift %s, L1 %.4f vs "
                      "rebuilt %.4f / without %.4f (explains %.2f)", cand.removed, cand.new, cand.record()["turn_deg"],
                      cand.record()["shift"], cand.l1_moved, cand.l1_rebuilt, cand.l1_without, cand.explained)
            best = chosen is None or cand.explained > chosen[0].explained
            if cand.explained >= config.relocate_min_explained and best:
                chosen = (cand, moved, rest)
        if chosen is not None:
            cand, moved, rest = chosen
            cand.accepted = True
            removed[torch.as_tensor(rows)] = True
            moved = replace(moved, ids=torch.arange(next_id, next_id + len(moved), dtype=torch.int64))
            next_id += len(moved)
            moved_ids.append(moved.ids.numpy())
            new = Gaussians.concat([rest, moved]) if len(rest) else moved
            rebuilt = new_side = None
            log.info("update: %d surveyed Gaussians moved (%.0f° turn, shift %s) replace the rebuilt object",
                     len(moved), cand.record()["turn_deg"], cand.record()["shift"])
    ids = np.concatenate(moved_ids) if moved_ids else np.zeros(0, np.int64)
    return new, removed, tried, ids, next_id
