"""The array layout of a site repository (ARCHITECTURE.md, "Storage: the campaign history").

```
/                        attrs: oscd_schema, site {id, name, created, cameras}, last_commit
/reference/splat/        means N×3, scales N×3 (log), quats N×4, opacities N (logits),
                         sh N×K×3 (float32), gaussian_id N (int64, -1 = free slot)
/reference/pose_index/   the pose index: one array per name + JSON attrs
/rounds/<NNN>/           attrs: round, status, stages, image_size, metrics, timings
    frames/names, poses F×4×4 (world-to-camera, NaN when unlocalised), intrinsics F×3×3,
        sizes F×2 (width, height), localised F, online_fraction F, refined_fraction F
    masks/online, masks/refined   F×H×W bool, one frame per chunk
    cues                 optional F×H×W (or F×C×H×W) float16, one frame per chunk
    splat/               attrs: what the round's scene update changed (counts, chunks)
```
The splat is a slot table: it is Morton-sorted and chunked in `chunk_rows` rows when
first written; later writes keep every surviving Gaussian in its row, free the rows of
removed ones, put new ones into free rows of chunks that are rewritten anyway and
append the rest, so a local change of the scene rewrites only a few chunks. The scene
after round k is `/reference/splat` at tag `round-k` (time travel), not a copy.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr
from pydantic import BaseModel, Field

from oscd_core.errors import InputError, StoreError

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1

# stored array name -> attribute of oscd_core.gaussians.Gaussians
SPLAT_FIELDS: dict[str, str] = {
    "means": "means", "scales": "log_scales", "quats": "quats",
    "opacities": "opacity_logits", "sh": "sh", "gaussian_id": "ids",
}
MASK_KINDS = ("online", "refined")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class StoreSettings(BaseModel):
    """Layout and history settings of the campaign store."""

    chunk_rows: int = Field(16384, ge=256, description="Gaussians per chunk of every splat array")
    frame_chunk: int = Field(256, ge=1, description="frames per chunk of the small per-frame arrays")
    compact_free_fraction: float = Field(
        0.25, gt=0, le=1, description="re-sort the splat in Morton order when this share of rows is free")
    batch_frames: int = Field(8, ge=1, description="frames per committed batch of a RoundWriter")
    cluster_eps: float | None = Field(
        None, gt=0, description="link distance of changed-region clusters (scene units); None = auto")
    cluster_eps_fraction: float = Field(
        0.02, gt=0, description="auto link distance as a fraction of the scene's bounding-box diagonal")
    cluster_spacing_factor: float = Field(
        3.0, gt=0, description="auto link distance at least this many times the scene's median 4th-neighbour spacing")
    min_cluster_size: int = Field(3, ge=1, description="smaller clusters of changed Gaussians are not reported")


PRESETS: dict[str, StoreSettings] = {
    # the default: ~16k-row chunks, a 2% local change rewrites one or two chunks per array
    "default": StoreSettings(),
    # finer chunks: smaller growth per round for large scenes, more objects on disk
    "fine": StoreSettings(chunk_rows=4096),
}


def round_key(k: int) -> str:
    return f"{int(k):03d}"


def round_tag(k: int) -> str:
    return f"round-{int(k):03d}"


def check_name(kind: str, name: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise InputError(f"invalid {kind} name {name!r}: use letters, digits, '.', '_' or '-' "
                         "(starting with a letter or digit)")
    return name


def jsonable(value: Any, what: str = "attribute") -> Any:
    """Convert numpy scalars/arrays to plain JSON; raise InputError on anything else."""
    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(type(o).__name__)
    try:
        return json.loads(json.dumps(value, default=default, allow_nan=True))
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what} is not JSON-serialisable ({exc}); pass numbers, strings, lists "
                         "or dicts") from exc


def _create(group: zarr.Group, name: str, shape, chunks, dtype, fill_value=None) -> zarr.Array:
    kwargs = {} if fill_value is None else {"fill_value": fill_value}
    return group.create_array(name, shape=tuple(shape), chunks=tuple(chunks), dtype=dtype,
                              overwrite=True, **kwargs)


def _delete(group: zarr.Group, name: str) -> None:
    if name in group:
        del group[name]


# ---------------------------------------------------------------------------------------
# Splat: Gaussians as a slot table
# ---------------------------------------------------------------------------------------
def splat_to_numpy(splat) -> dict[str, np.ndarray]:
    """Stored-name → numpy array for a `Gaussians` or a mapping with either naming."""
    out: dict[str, np.ndarray] = {}
    for stored, attr in SPLAT_FIELDS.items():
        if isinstance(splat, Mapping):
            value = splat[stored] if stored in splat else splat.get(attr)
        else:
            value = getattr(splat, attr, None)
        if value is None:
            raise InputError(f"splat has no {attr!r} ({stored!r}) array")
        if hasattr(value, "detach"):
            value = value.detach().cpu().numpy()
        out[stored] = np.ascontiguousarray(value, dtype=np.int64 if stored == "gaussian_id" else np.float32)
    n = len(out["means"])
    expected = {"means": (n, 3), "scales": (n, 3), "quats": (n, 4), "opacities": (n,), "gaussian_id": (n,)}
    for name, shape in expected.items():
        if out[name].shape != shape:
            raise InputError(f"splat array {name} has shape {out[name].shape}, expected {shape}")
    if out["sh"].ndim != 3 or out["sh"].shape[0] != n or out["sh"].shape[2] != 3:
        raise InputError(f"splat array sh has shape {out['sh'].shape}, expected ({n}, K, 3)")
    ids = out["gaussian_id"]
    if n and ids.min() < 0:
        raise InputError("Gaussian ids must be non-negative")
    if len(np.unique(ids)) != n:
        raise InputError("Gaussian ids must be unique within a splat")
    return out


def numpy_to_gaussians(arrays: Mapping[str, np.ndarray]):
    """Build an `oscd_core.gaussians.Gaussians` (CPU tensors) from stored arrays."""
    import torch

    from oscd_core.gaussians import Gaussians

    return Gaussians(**{attr: torch.from_numpy(np.ascontiguousarray(arrays[stored]))
                        for stored, attr in SPLAT_FIELDS.items()})


@dataclass
class SplatWriteStats:
    """What one splat write did to the slot table."""

    n_gaussians: int
    n_slots: int
    added: int
    removed: int
    modified: int
    chunks_written: int
    chunks_total: int
    relayout: bool

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _row_chunks(rows: np.ndarray, chunk_rows: int) -> np.ndarray:
    return np.unique(np.asarray(rows, np.int64) // chunk_rows)


def _rows_differ(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-row inequality (NaN == NaN) of two equally shaped arrays."""
    diff = (a != b) & ~(np.isnan(a) & np.isnan(b)) if a.dtype.kind == "f" else (a != b)
    return diff.reshape(len(a), -1).any(1) if diff.ndim > 1 else diff


def _write_runs(arr: zarr.Array, table: np.ndarray, chunks: np.ndarray, chunk_rows: int) -> None:
    """Write `table` rows of the given chunk indices, merging consecutive chunks."""
    if len(chunks) == 0:
        return
    n = len(table)
    starts = [chunks[0]]
    ends = []
    for a, b in zip(chunks[:-1], chunks[1:]):
        if b != a + 1:
            ends.append(a)
            starts.append(b)
    ends.append(chunks[-1])
    for s, e in zip(starts, ends):
        r0, r1 = int(s) * chunk_rows, min(n, (int(e) + 1) * chunk_rows)
        arr[r0:r1] = table[r0:r1]


def _full_write(group: zarr.Group, new: dict[str, np.ndarray], chunk_rows: int) -> int:
    from oscd_core.gaussians import morton_order

    perm = morton_order(new["means"]) if len(new["means"]) else np.zeros(0, np.int64)
    n = len(perm)
    chunks_written = 0
    for name in SPLAT_FIELDS:
        data = new[name][perm]
        fill = -1 if name == "gaussian_id" else 0.0
        arr = _create(group, name, data.shape, (chunk_rows,) + data.shape[1:], data.dtype, fill)
        if n:
            arr[:] = data
        chunks_written += math.ceil(n / chunk_rows)
    group.attrs.update({"n_gaussians": n, "n_slots": n, "chunk_rows": chunk_rows, "layout": "morton-slots"})
    return chunks_written


def write_splat(group: zarr.Group, splat, settings: StoreSettings, relayout: bool = False) -> SplatWriteStats:
    """Write `splat` into the slot-table group, rewriting only chunks that change.

    Gaussians are matched by id: a surviving Gaussian keeps its row, a removed one
    frees it, a new one fills a free row of a chunk that is rewritten anyway or is
    appended. When too many rows are free (or `relayout`), the table is re-sorted."""
    new = splat_to_numpy(splat)
    n_new = len(new["gaussian_id"])
    if not ("gaussian_id" in group and all(name in group for name in SPLAT_FIELDS)):
        written = _full_write(group, new, settings.chunk_rows)
        return SplatWriteStats(n_new, n_new, n_new, 0, 0, written, written, True)

    chunk_rows = int(group["gaussian_id"].chunks[0])
    old = {name: group[name][:] for name in SPLAT_FIELDS}
    old_ids = old["gaussian_id"]
    n_slots = len(old_ids)
    live = np.flatnonzero(old_ids >= 0)
    order = np.argsort(old_ids[live], kind="stable")
    sorted_ids, sorted_rows = old_ids[live][order], live[order]
    if len(sorted_ids):
        pos = np.minimum(np.searchsorted(sorted_ids, new["gaussian_id"]), len(sorted_ids) - 1)
        found = sorted_ids[pos] == new["gaussian_id"]
    else:
        pos, found = np.zeros(n_new, np.int64), np.zeros(n_new, bool)
    kept_rows = sorted_rows[pos[found]]
    removed_rows = np.setdiff1d(live, kept_rows)
    added_idx = np.flatnonzero(~found)
    same_shape = tuple(group["sh"].shape[1:]) == new["sh"].shape[1:]
    modified_rows = np.zeros(len(kept_rows), bool)
    for name in SPLAT_FIELDS:
        if name == "sh" and not same_shape:
            modified_rows[:] = True
            continue
        modified_rows |= _rows_differ(new[name][found], old[name][kept_rows])
    modified = int(modified_rows.sum())

    free_min = max(n_slots - n_new, 0)  # free rows left even if every new Gaussian fills one
    if not same_shape:
        log.info("splat SH size changed %s -> %s: rewriting it", group["sh"].shape[1:], new["sh"].shape[1:])
    elif free_min > settings.compact_free_fraction * max(n_slots, 1):
        log.info("splat has %.0f%% free rows: re-sorting it in Morton order", 100 * free_min / n_slots)
    if relayout or not same_shape or free_min > settings.compact_free_fraction * max(n_slots, 1):
        written = _full_write(group, new, chunk_rows if same_shape else settings.chunk_rows)
        return SplatWriteStats(n_new, n_new, len(added_idx), len(removed_rows), modified,
                               written, written, True)

    table = {name: a.copy() for name, a in old.items()}
    changed_rows = np.zeros(n_slots, bool)
    changed_rows[kept_rows[modified_rows]] = True
    changed_rows[removed_rows] = True
    for name in SPLAT_FIELDS:
        table[name][kept_rows] = new[name][found]
        table[name][removed_rows] = -1 if name == "gaussian_id" else 0

    # New Gaussians: first into free rows of chunks rewritten anyway, then appended.
    n_append = 0
    if len(added_idx):
        from oscd_core.gaussians import morton_order

        added_idx = added_idx[morton_order(new["means"][added_idx])]
        dirty = _row_chunks(np.flatnonzero(changed_rows), chunk_rows)
        free = np.flatnonzero(table["gaussian_id"] < 0)
        rows_fill = free[np.isin(free // chunk_rows, dirty)][:len(added_idx)]
        take = len(rows_fill)
        n_append = len(added_idx) - take
        for name in SPLAT_FIELDS:
            table[name][rows_fill] = new[name][added_idx[:take]]
            if n_append:
                table[name] = np.concatenate([table[name], new[name][added_idx[take:]]])
    total = n_slots + n_append

    chunks_written = 0
    for name in SPLAT_FIELDS:
        arr = group[name]
        dirty = _row_chunks(np.flatnonzero(_rows_differ(table[name][:n_slots], old[name])), chunk_rows)
        if n_append:
            arr.resize((total,) + tuple(arr.shape[1:]))
            dirty = np.union1d(dirty, np.arange(n_slots // chunk_rows, math.ceil(total / chunk_rows)))
        _write_runs(arr, table[name], dirty, chunk_rows)
        chunks_written += len(dirty)
    group.attrs.update({"n_gaussians": n_new, "n_slots": total})
    return SplatWriteStats(n_new, total, len(added_idx), len(removed_rows), modified, chunks_written,
                           len(SPLAT_FIELDS) * math.ceil(total / chunk_rows), False)


def read_splat(group: zarr.Group, include_free: bool = False) -> dict[str, np.ndarray]:
    """The live rows of a slot-table group as stored-name → numpy array."""
    if "gaussian_id" not in group:
        raise StoreError(f"no splat stored at {group.path or '/'}; run the reference survey first")
    arrays = {name: group[name][:] for name in SPLAT_FIELDS}
    if not include_free:
        keep = arrays["gaussian_id"] >= 0
        arrays = {name: a[keep] for name, a in arrays.items()}
    return arrays


# ---------------------------------------------------------------------------------------
# Pose index: named arrays + JSON attrs
# ---------------------------------------------------------------------------------------
def write_pose_index(parent: zarr.Group, arrays: Mapping[str, np.ndarray], attrs: Mapping | None = None) -> None:
    _delete(parent, "pose_index")
    group = parent.create_group("pose_index")
    for name, value in arrays.items():
        check_name("pose-index array", name)
        a = np.asarray(value.detach().cpu().numpy() if hasattr(value, "detach") else value)
        if a.dtype.kind == "O":
            raise InputError(f"pose-index array {name!r} has dtype object; store numbers or strings")
        if a.ndim == 0:
            a = a.reshape(1)
            group.attrs.update({f"_scalar_{name}": True})
        row_bytes = max(1, a.itemsize * int(np.prod(a.shape[1:], dtype=np.int64)))
        rows = max(1, min(a.shape[0] or 1, (4 << 20) // row_bytes))
        dtype = str if a.dtype.kind in "UT" else a.dtype  # variable-length UTF-8 strings
        arr = _create(group, name, a.shape, (rows,) + a.shape[1:], dtype)
        if a.size:
            arr[...] = a
    group.attrs.update({"attrs": jsonable(dict(attrs or {}), "pose-index attribute"),
                        "names": sorted(arrays)})


def read_pose_index(parent: zarr.Group) -> tuple[dict[str, np.ndarray], dict]:
    if "pose_index" not in parent:
        raise StoreError("no pose index stored; run the reference survey first")
    group = parent["pose_index"]
    meta = dict(group.attrs)
    out = {}
    for name in meta.get("names", sorted(group.array_keys())):
        a = group[name][...]
        out[name] = a.reshape(()) if meta.get(f"_scalar_{name}") else a
    return out, dict(meta.get("attrs", {}))


# ---------------------------------------------------------------------------------------
# Rounds
# ---------------------------------------------------------------------------------------
def create_round(rounds: zarr.Group, k: int, image_size: tuple[int, int], settings: StoreSettings,
                 attrs: Mapping | None = None) -> zarr.Group:
    """Create (or recreate, emptied) the group of round k for H×W frames."""
    h, w = (int(v) for v in image_size)
    if h <= 0 or w <= 0:
        raise InputError(f"invalid image size {image_size}: expected (height, width) > 0")
    key = round_key(k)
    _delete(rounds, key)
    g = rounds.create_group(key)
    fc = settings.frame_chunk
    frames = g.create_group("frames")
    _create(frames, "names", (0,), (fc,), str)
    _create(frames, "poses", (0, 4, 4), (fc, 4, 4), "f8", np.nan)
    _create(frames, "intrinsics", (0, 3, 3), (fc, 3, 3), "f8", np.nan)
    _create(frames, "sizes", (0, 2), (fc, 2), "i4", 0)
    _create(frames, "localised", (0,), (fc,), bool, False)
    for kind in MASK_KINDS:
        _create(frames, f"{kind}_fraction", (0,), (fc,), "f4", np.nan)
    masks = g.create_group("masks")
    for kind in MASK_KINDS:
        _create(masks, kind, (0, h, w), (1, h, w), bool, False)
    g.attrs.update({"round": int(k), "status": "running", "stages": [], "image_size": [h, w],
                    "metrics": {}, "timings": {}, **dict(attrs or {})})
    return g


def _grow(arr: zarr.Array, n: int) -> None:
    if arr.shape[0] < n:
        arr.resize((n,) + tuple(arr.shape[1:]))


def _camera_arrays(cameras: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    b = len(cameras)
    poses = np.full((b, 4, 4), np.nan)
    K = np.full((b, 3, 3), np.nan)
    sizes = np.zeros((b, 2), np.int32)
    for i, cam in enumerate(cameras):
        if cam is None:
            continue
        poses[i] = cam.world_to_camera
        K[i] = cam.K
        sizes[i] = (cam.width, cam.height)
    return poses, K, sizes


def _check_masks_shape(mask, image_size: tuple[int, int], name: str) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != tuple(image_size):
        raise InputError(f"mask of frame {name!r} has shape {m.shape} but the round's frames are "
                         f"{image_size[0]}×{image_size[1]}; resize it to the round's size")
    return m.astype(bool, copy=False)


def _check_masks(g: zarr.Group, masks, count: int, what: str) -> np.ndarray:
    h, w = g.attrs["image_size"]
    m = np.asarray(masks)
    if m.ndim == 2:
        m = m[None]
    if m.shape != (count, h, w):
        raise InputError(f"{what}: got masks of shape {m.shape}, round {g.attrs['round']} expects "
                         f"({count}, {h}, {w}); resize frames to the round's image size")
    return m.astype(bool, copy=False)


def append_frames(g: zarr.Group, names: Sequence[str], cameras: Sequence | None = None,
                  localised: Sequence[bool] | None = None, masks=None, cues=None) -> tuple[int, int]:
    """Append a batch of frames (online results) to round group `g`; returns (start, end)."""
    frames = g["frames"]
    names = [str(n) for n in names]
    b = len(names)
    if b == 0:
        return frames["names"].shape[0], frames["names"].shape[0]
    cameras = list(cameras) if cameras is not None else [None] * b
    if len(cameras) != b:
        raise InputError(f"{b} frame names but {len(cameras)} cameras")
    loc = np.array([c is not None for c in cameras] if localised is None else localised, bool)
    if len(loc) != b:
        raise InputError(f"{b} frame names but {len(loc)} localised flags")
    start = frames["names"].shape[0]
    existing = set(frames["names"][:].tolist()) if start else set()
    dup = [n for n in names if n in existing] or ([n for n in names if names.count(n) > 1])
    if dup:
        raise InputError(f"frame {dup[0]!r} is already in round {g.attrs['round']}; frame names must be unique")
    end = start + b
    poses, K, sizes = _camera_arrays(cameras)
    for name, data in (("names", np.array(names, dtype=str)), ("poses", poses), ("intrinsics", K),
                       ("sizes", sizes), ("localised", loc)):
        _grow(frames[name], end)
        frames[name][start:end] = data
    if masks is not None:
        write_masks(g, "online", masks, start)
    if cues is not None:
        write_cues(g, cues, start)
    return start, end


def write_masks(g: zarr.Group, kind: str, masks, start: int = 0) -> None:
    if kind not in MASK_KINDS:
        raise InputError(f"unknown mask kind {kind!r}: use one of {', '.join(MASK_KINDS)}")
    n_frames = g["frames/names"].shape[0]
    m = np.asarray(masks)
    m = _check_masks(g, m, m.shape[0] if m.ndim == 3 else 1, f"{kind} masks of round {g.attrs['round']}")
    end = start + len(m)
    if end > n_frames:
        raise InputError(f"{kind} masks for frames {start}..{end - 1} but round {g.attrs['round']} has "
                         f"{n_frames} frames; append the frames first")
    arr = g["masks"][kind]
    _grow(arr, n_frames)
    arr[start:end] = m
    frac = g["frames"][f"{kind}_fraction"]
    _grow(frac, n_frames)
    frac[start:end] = m.reshape(len(m), -1).mean(1).astype(np.float32)


def write_cues(g: zarr.Group, cues, start: int = 0) -> None:
    """Write float16 cues (B×H×W or B×C×H×W) of frames start.. of round group `g`."""
    c = np.asarray(cues, dtype=np.float16)
    h, w = g.attrs["image_size"]
    if c.ndim == 2:
        c = c[None]
    if c.ndim not in (3, 4) or tuple(c.shape[-2:]) != (h, w):
        raise InputError(f"cues of shape {c.shape} do not match round image size {h}×{w}: "
                         "pass B×H×W or B×C×H×W")
    n_frames = g["frames/names"].shape[0]
    end = start + c.shape[0]
    if end > n_frames:
        raise InputError(f"cues for frames {start}..{end - 1} but the round has {n_frames} frames")
    if "cues" not in g:
        _create(g, "cues", (n_frames,) + c.shape[1:], (1,) + c.shape[1:], "f2", 0.0)
    arr = g["cues"]
    if tuple(arr.shape[1:]) != c.shape[1:]:
        raise InputError(f"cues of shape {c.shape[1:]} per frame, but this round stores {arr.shape[1:]}")
    _grow(arr, n_frames)
    arr[start:end] = c
