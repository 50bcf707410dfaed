"""The change history of a site in 3D (`oscd changes`, `oscd diff`): every changed region of
every completed round, from the store's splat diff of round k-1 → k (`storage.queries`:
`SiteView.round_summary`, `ChangedRegion`), with the frames of round k that saw it.

A region's kind is its dominant change: `added` (new Gaussians), `removed`, or
`appearance` (the same Gaussians, changed). A frame saw a region when the region's centre
projects inside the frame in front of its camera (localised frames only).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from oscd_core.errors import InputError


def region_kind(region) -> str:
    counts = {"added": region.added, "removed": region.removed, "appearance": region.modified}
    return max(counts, key=counts.get)


def frames_seeing(frames: dict[str, np.ndarray], point) -> list[str]:
    """Names of the frames whose camera (w2c pose, intrinsics, size) sees `point` in front of it."""
    names = frames.get("names")
    if names is None or "poses" not in frames or "intrinsics" not in frames:
        return []
    p = np.append(np.asarray(point, np.float64), 1.0)
    sizes = frames.get("sizes")
    out = []
    for i, name in enumerate(names.tolist()):
        pose, K = frames["poses"][i], frames["intrinsics"][i]
        if not np.all(np.isfinite(pose)) or not np.all(np.isfinite(K)):
            continue
        pc = (pose @ p)[:3]
        if pc[2] <= 1e-6:
            continue
        u, v = K[0, 0] * pc[0] / pc[2] + K[0, 2], K[1, 1] * pc[1] / pc[2] + K[1, 2]
        w, h = (sizes[i][0], sizes[i][1]) if sizes is not None else (2 * K[0, 2], 2 * K[1, 2])
        if 0 <= u < w and 0 <= v < h:
            out.append(str(name))
    return out


def parse_point(text: str) -> tuple[float, float, float]:
    try:
        xyz = tuple(float(v) for v in text.split(","))
    except ValueError:
        xyz = ()
    if len(xyz) != 3:
        raise InputError(f"--near takes X,Y,Z (three numbers), not {text!r}")
    return xyz   # type: ignore[return-value]


def _distance_to_box(point, lo, hi) -> float:
    p, lo, hi = (np.asarray(a, np.float64) for a in (point, lo, hi))
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))


def changed_regions(site, since: int = 0, near=None, radius: float | None = None) -> list[dict[str, Any]]:
    """Every changed 3D region of every completed round k > `since` (round, kind, box,
    centroid, Gaussians, frames that saw it); with `near`, only regions whose box lies
    within `radius` of that point."""
    if near is not None and radius is None:
        raise InputError("--near needs --radius R")
    out: list[dict[str, Any]] = []
    view = site.view()
    for k in site.completed_rounds():
        if k == 0 or k <= since:
            continue
        splat = view.round_summary(k).splat
        if splat is None:
            continue
        frames = view.frames(k)
        for i, r in enumerate(splat.regions):
            dist = None if near is None else _distance_to_box(near, r.box_min, r.box_max)
            if dist is not None and dist > radius:
                continue
            out.append({"round": k, "region": i, "kind": region_kind(r), "box_min": list(r.box_min),
                        "box_max": list(r.box_max), "centroid": list(r.centroid), "gaussians": r.n_gaussians,
                        "added": r.added, "removed": r.removed, "modified": r.modified,
                        "frames": frames_seeing(frames, r.centroid),
                        **({"distance": dist} if dist is not None else {})})
    return out


def round_diff(site, a: int, b: int) -> dict[str, Any]:
    """The store's diff of the site after round a vs after round b (both completed)."""
    done = site.completed_rounds()
    for k in (a, b):
        if k not in done:
            raise InputError(f"site {site.id!r}: round {k} is not complete (completed: {done})")
    return site.view().diff_rounds(a, b).model_dump(mode="json")
