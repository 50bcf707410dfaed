"""History queries over a site: rounds, change summaries, masks, round diffs, time travel.

A `SiteView` reads one snapshot of a site (the tip, a round's tag or any snapshot id).
Change summaries compare the splat after a round with the splat after the previous
round by stable Gaussian id (added / removed / modified) and group the changed
Gaussians into 3D regions: single-linkage clusters (DBSCAN with min_samples = 1) of
their centres with an axis-aligned box each (METHOD.md §5, scene update).
"""

from __future__ import annotations

import datetime as _dt
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import zarr
from pydantic import BaseModel

from oscd_core.errors import InputError, StoreError

from . import schema
from .schema import SPLAT_FIELDS, StoreSettings, round_key, round_tag

if TYPE_CHECKING:
    from .store import SiteStore

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# Result models
# ---------------------------------------------------------------------------------------
class CommitInfo(BaseModel):
    """One commit of a site's history."""

    snapshot_id: str
    parent_id: str | None
    written_at: _dt.datetime
    message: str
    stage: str | None = None
    round: int | None = None
    flow_run_id: str | None = None
    config_hash: str | None = None
    tags: list[str] = []
    metadata: dict[str, Any] = {}

    @classmethod
    def from_snapshot(cls, info, tags: list[str]) -> "CommitInfo":
        meta = dict(info.metadata or {})
        return cls(snapshot_id=info.id, parent_id=info.parent_id, written_at=info.written_at,
                   message=info.message, stage=meta.get("stage"), round=meta.get("round"),
                   flow_run_id=meta.get("flow_run_id"), config_hash=meta.get("config_hash"),
                   tags=tags, metadata=meta)


class SiteInfo(BaseModel):
    id: str
    name: str
    created: str | None = None
    cameras: dict[str, dict] = {}
    attrs: dict[str, Any] = {}
    n_gaussians: int | None = None
    rounds: list[int] = []
    completed_rounds: list[int] = []
    snapshot_id: str


class _RoundFields(BaseModel):
    """What every round listing says of a round."""

    round: int
    status: str
    stages: list[str]
    frames: int
    localised: int
    image_size: tuple[int, int]


class RoundInfo(_RoundFields):
    started: str | None = None
    completed: str | None = None
    tag: str | None = None


class FrameChange(BaseModel):
    index: int
    name: str
    localised: bool
    online_fraction: float | None
    refined_fraction: float | None


class ChangedRegion(BaseModel):
    """A connected 3D region of changed Gaussians."""

    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]
    centroid: tuple[float, float, float]
    n_gaussians: int
    added: int
    removed: int
    modified: int


class SplatChange(BaseModel):
    """How the splat changed between two states (counts and 3D regions)."""

    gaussians_before: int
    gaussians_after: int
    added: int
    removed: int
    modified: int
    regions: list[ChangedRegion]


class RoundSummary(_RoundFields):
    frame_changes: list[FrameChange]
    metrics: dict[str, Any]
    timings: dict[str, Any]
    splat: SplatChange | None
    tag: str | None = None


class RoundDiff(BaseModel):
    """The difference between the site after round a and after round b."""

    round_a: int
    round_b: int
    splat: SplatChange
    frames: tuple[int, int]
    localised: tuple[int, int]
    metrics: tuple[dict[str, Any], dict[str, Any]]


@dataclass
class SplatDiff:
    """Gaussian ids added / removed / modified between two splats, with positions."""

    added_ids: np.ndarray
    removed_ids: np.ndarray
    modified_ids: np.ndarray
    added_means: np.ndarray
    removed_means: np.ndarray
    modified_means: np.ndarray
    n_before: int
    n_after: int


# ---------------------------------------------------------------------------------------
# Pure functions
# ---------------------------------------------------------------------------------------
def diff_splats(before: Mapping[str, np.ndarray], after: Mapping[str, np.ndarray]) -> SplatDiff:
    """Compare two splats (stored-name arrays) by stable Gaussian id."""
    ia, ib = before["gaussian_id"], after["gaussian_id"]
    common, pa, pb = np.intersect1d(ia, ib, assume_unique=True, return_indices=True)
    changed = np.zeros(len(common), bool)
    for name in SPLAT_FIELDS:
        if name == "gaussian_id":
            continue
        a, b = before[name][pa], after[name][pb]
        if a.shape[1:] != b.shape[1:]:
            changed[:] = True
            continue
        d = (a != b) & ~(np.isnan(a) & np.isnan(b))
        changed |= d.reshape(len(d), -1).any(1)
    rem = ~np.isin(ia, ib, assume_unique=True)
    add = ~np.isin(ib, ia, assume_unique=True)
    return SplatDiff(ib[add], ia[rem], common[changed], after["means"][add], before["means"][rem],
                     after["means"][pb[changed]], len(ia), len(ib))


def cluster_regions(points: np.ndarray, labels: np.ndarray, eps: float,
                    min_size: int = 1) -> list[ChangedRegion]:
    """Single-linkage clusters (link distance eps) of points; labels 0/1/2 = added/removed/modified."""
    from oscd_core.gaussians import single_linkage

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return []
    comp = single_linkage(pts, eps)
    regions = []
    for c in range(int(comp.max()) + 1):
        idx = np.flatnonzero(comp == c)
        if len(idx) < min_size:
            continue
        p, lab = pts[idx], labels[idx]
        regions.append(ChangedRegion(
            box_min=tuple(p.min(0).tolist()), box_max=tuple(p.max(0).tolist()),
            centroid=tuple(p.mean(0).tolist()), n_gaussians=len(idx),
            added=int((lab == 0).sum()), removed=int((lab == 1).sum()), modified=int((lab == 2).sum())))
    regions.sort(key=lambda r: -r.n_gaussians)
    return regions


def auto_link_distance(splat: Mapping[str, np.ndarray], settings: StoreSettings, sample: int = 20000,
                       seed: int = 0) -> float:
    """Link distance of changed-region clusters: the larger of a fraction of the scene's
    bounding-box diagonal and a multiple of its typical spacing (median 4th-neighbour
    distance), so sparse and dense scenes both give connected regions."""
    from oscd_core.gaussians import typical_spacing

    pts = np.asarray(splat["means"], np.float64).reshape(-1, 3)
    if len(pts) < 5:
        return 1.0
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    eps = float(np.linalg.norm(hi - lo)) * settings.cluster_eps_fraction
    return max(eps, settings.cluster_spacing_factor * typical_spacing(pts, sample, seed)) or 1.0


def summarise_splat_change(before: Mapping[str, np.ndarray], after: Mapping[str, np.ndarray],
                           settings: StoreSettings) -> SplatChange:
    d = diff_splats(before, after)
    pts = np.concatenate([d.added_means, d.removed_means, d.modified_means]).reshape(-1, 3)
    labels = np.concatenate([np.zeros(len(d.added_ids)), np.ones(len(d.removed_ids)),
                             np.full(len(d.modified_ids), 2)]).astype(np.int8)
    eps = settings.cluster_eps if settings.cluster_eps is not None else auto_link_distance(after, settings)
    return SplatChange(gaussians_before=d.n_before, gaussians_after=d.n_after, added=len(d.added_ids),
                       removed=len(d.removed_ids), modified=len(d.modified_ids),
                       regions=cluster_regions(pts, labels, eps, settings.min_cluster_size))


# ---------------------------------------------------------------------------------------
# A read-only view of one snapshot
# ---------------------------------------------------------------------------------------
class SiteView:
    """The site at one snapshot: site attrs, reference splat, pose index, rounds."""

    def __init__(self, site: "SiteStore", root: zarr.Group, snapshot_id: str):
        self.site = site
        self.root = root
        self.snapshot_id = snapshot_id

    def __repr__(self) -> str:
        return f"SiteView({self.site.id!r} @ {self.snapshot_id})"

    # -- site & reference ---------------------------------------------------------------
    def info(self) -> SiteInfo:
        site = dict(self.root.attrs.get("site", {}))
        n = None
        if "reference" in self.root and "splat" in self.root["reference"]:
            n = self.root["reference/splat"].attrs.get("n_gaussians")
        known = {"id", "name", "created", "cameras"}
        return SiteInfo(id=site.get("id", self.site.id), name=site.get("name", self.site.id),
                        created=site.get("created"), cameras=site.get("cameras", {}),
                        attrs={k: v for k, v in site.items() if k not in known}, n_gaussians=n,
                        rounds=self.round_numbers(), completed_rounds=self.site.completed_rounds(),
                        snapshot_id=self.snapshot_id)

    def cameras(self) -> dict:
        """Site camera models as `oscd_core.camera.Camera` objects."""
        from oscd_core.camera import Camera

        return {k: Camera.from_dict(v) for k, v in self.root.attrs.get("site", {}).get("cameras", {}).items()}

    def has_reference(self) -> bool:
        return "reference" in self.root and "splat" in self.root["reference"]

    def reference_splat(self, as_numpy: bool = False):
        """The reference splat: a `Gaussians` (CPU), or stored-name numpy arrays."""
        if not self.has_reference():
            raise StoreError(f"site {self.site.id!r} has no reference scene at this snapshot; "
                             "run the reference survey first")
        arrays = schema.read_splat(self.root["reference/splat"])
        return arrays if as_numpy else schema.numpy_to_gaussians(arrays)

    def pose_index(self) -> tuple[dict[str, np.ndarray], dict]:
        if "reference" not in self.root:
            raise StoreError(f"site {self.site.id!r} has no pose index; run the reference survey first")
        return schema.read_pose_index(self.root["reference"])

    # -- rounds -------------------------------------------------------------------------
    def round_numbers(self) -> list[int]:
        if "rounds" not in self.root:
            return []
        return sorted(int(k) for k in self.root["rounds"].group_keys() if k.isdigit())

    def _round(self, k: int) -> zarr.Group:
        key = round_key(k)
        if "rounds" not in self.root or key not in self.root["rounds"]:
            raise StoreError(f"site {self.site.id!r} has no round {k}; rounds: {self.round_numbers() or 'none'}")
        return self.root["rounds"][key]

    def round_info(self, k: int) -> RoundInfo:
        g = self._round(k)
        a = dict(g.attrs)
        loc = g["frames/localised"][:]
        tag = round_tag(k) if k in self.site.completed_rounds() else None
        return RoundInfo(round=k, status=a.get("status", "unknown"), stages=a.get("stages", []),
                         frames=len(loc), localised=int(loc.sum()), image_size=tuple(a["image_size"]),
                         started=a.get("started"), completed=a.get("completed"), tag=tag)

    def rounds(self) -> list[RoundInfo]:
        return [self.round_info(k) for k in self.round_numbers()]

    def frames(self, k: int) -> dict[str, np.ndarray]:
        """Per-frame arrays of round k: names, poses, intrinsics, sizes, localised, fractions."""
        f = self._round(k)["frames"]
        return {name: f[name][:] for name in f.array_keys()}

    def _frame_index(self, g: zarr.Group, frame: int | str) -> int:
        n = g["frames/names"].shape[0]
        if isinstance(frame, str):
            names = g["frames/names"][:].tolist()
            if frame not in names:
                raise InputError(f"round {g.attrs['round']} has no frame {frame!r}")
            return names.index(frame)
        if not -n <= int(frame) < n:
            raise InputError(f"round {g.attrs['round']} has {n} frames; frame {frame} is out of range")
        return int(frame) % n

    def masks(self, k: int, frame: int | str, kind: str = "online") -> np.ndarray:
        """The H×W bool mask of one frame (by index or name); kind "online" or "refined"."""
        if kind not in schema.MASK_KINDS:
            raise InputError(f"unknown mask kind {kind!r}: use one of {', '.join(schema.MASK_KINDS)}")
        g = self._round(k)
        i = self._frame_index(g, frame)
        arr = g["masks"][kind]
        if i >= arr.shape[0]:
            raise StoreError(f"round {k} has no {kind} mask for frame {i} yet")
        return arr[i]

    def cues(self, k: int, frame: int | str) -> np.ndarray:
        g = self._round(k)
        if "cues" not in g:
            raise StoreError(f"round {k} stored no cues")
        return g["cues"][self._frame_index(g, frame)]

    def round_splat(self, k: int) -> dict[str, Any]:
        """What the scene update of round k recorded (counts and chunks written)."""
        g = self._round(k)
        return dict(g["splat"].attrs) if "splat" in g else {}

    # -- summaries & diffs --------------------------------------------------------------
    def _splat_after(self, k: int) -> dict[str, np.ndarray] | None:
        """The splat after round k: its tag when complete, else this view if it holds round k."""
        if k in self.site.completed_rounds():
            view = self.site.at(k)
        elif k == 0 or k in self.round_numbers():
            view = self
        else:
            return None
        return view.reference_splat(as_numpy=True) if view.has_reference() else None

    def round_summary(self, k: int) -> RoundSummary:
        """Frames, localised count, changed-pixel fraction per frame, splat change vs round k-1."""
        info = self.round_info(k)
        g = self._round(k)
        f = g["frames"]
        names = f["names"][:].tolist()
        loc = f["localised"][:]
        fr = {kind: f[f"{kind}_fraction"][:] for kind in schema.MASK_KINDS}

        def frac(kind, i):
            a = fr[kind]
            return None if i >= len(a) or not np.isfinite(a[i]) else float(a[i])

        changes = [FrameChange(index=i, name=n, localised=bool(loc[i]), online_fraction=frac("online", i),
                               refined_fraction=frac("refined", i)) for i, n in enumerate(names)]
        splat = None
        before, after = self._splat_after(k - 1), self._splat_after(k)
        if before is not None and after is not None:
            splat = summarise_splat_change(before, after, self.site.settings)
        a = dict(g.attrs)
        return RoundSummary(round=k, status=info.status, stages=info.stages, frames=info.frames,
                            localised=info.localised, image_size=info.image_size, frame_changes=changes,
                            metrics=a.get("metrics", {}), timings=a.get("timings", {}), splat=splat,
                            tag=info.tag)

    def diff_rounds(self, a: int, b: int) -> RoundDiff:
        """Compare the site after round a with the site after round b (both completed)."""
        va, vb = self.site.at(a), self.site.at(b)
        sa, sb = va.reference_splat(as_numpy=True), vb.reference_splat(as_numpy=True)
        ia = va.round_info(a) if a > 0 else None
        ib = vb.round_info(b) if b > 0 else None
        ma = dict(va._round(a).attrs.get("metrics", {})) if a > 0 else {}
        mb = dict(vb._round(b).attrs.get("metrics", {})) if b > 0 else {}
        return RoundDiff(round_a=a, round_b=b, splat=summarise_splat_change(sa, sb, self.site.settings),
                         frames=(ia.frames if ia else 0, ib.frames if ib else 0),
                         localised=(ia.localised if ia else 0, ib.localised if ib else 0),
                         metrics=(ma, mb))

    def splat_diff(self, a: int, b: int) -> SplatDiff:
        """Ids (and positions) of the Gaussians added/removed/modified from round a to b."""
        return diff_splats(self.site.at(a).reference_splat(as_numpy=True),
                           self.site.at(b).reference_splat(as_numpy=True))
