"""The stages of a campaign as plain functions: oscd_core algorithms + the campaign store.

Each function is one stage of `reference_survey` (SfM → 3DGS → pose index → commit) or of
`inspection_round` (online detection → post-refinement → commit + tag), usable from a
notebook without Prefect (ARCHITECTURE.md, "Orchestration"). `tasks/__init__.py` wraps
them as Prefect tasks (cache policy, retries, logging only) and `flows/` orders them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from oscd_core.camera import Camera, Frame
from oscd_core.errors import InputError, StoreError
from oscd_core.io import IMAGE_SUFFIXES, image_size, list_images, load_gt_masks
from oscd_core.metrics import evaluate_masks
from oscd_core.recon.reference import ReferenceCameras, build_index, reference_cameras, train_gaussians

log = logging.getLogger(__name__)

STOP_MARKER = "DONE"
SURVEY_STAGE = "survey"
DETECT_STAGE = "detect"
REFINE_STAGE = "refine"


# ---------------------------------------------------------------------------------------
# settings
# ---------------------------------------------------------------------------------------
class SurveyConfig(BaseModel):
    """Presets of the reference-survey stages (each a preset name of its stage)."""

    sfm: str = Field("cpu", description="SfMConfig preset (ignored when a COLMAP model is given)")
    train: str | dict = Field("cpu", description="TrainConfig preset, or {'preset': name, **overrides}")
    pose: str = Field("cpu", description="PoseConfig preset of the pose index")


class RoundConfig(BaseModel):
    """Settings of an inspection round."""

    change: str | dict = Field("cpu", description="ChangeConfig preset, or {'preset': name, **overrides}")
    refine_steps: int | None = Field(None, description="post-refinement steps (None: the preset's)")
    batch_frames: int = Field(8, ge=1, description="frames per committed batch while the round runs")
    store_cues: bool = Field(True, description="store each frame's combined cue C (float16) for the report")


class FrameSource(BaseModel):
    """Where a round's frames come from: a folder, possibly still being filled.

    watch=False: the images in the folder now. watch=True: also frames that arrive until
    the `stop_marker` file appears, `count` frames were seen or `timeout` s pass without
    a new frame."""

    folder: str
    watch: bool = False
    stop_marker: str = STOP_MARKER
    count: int | None = Field(None, ge=1)
    timeout: float | None = Field(None, gt=0)
    gt_dir: str | None = Field(None, description="ground-truth masks (same basenames), for metrics")


def config_hash(*configs: BaseModel | Mapping | None) -> str:
    doc = [c.model_dump(mode="json") if isinstance(c, BaseModel) else c for c in configs]
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------
# inputs: image folders
# ---------------------------------------------------------------------------------------
def check_image_folder(folder: str | Path, what: str = "images", expected_size: tuple[int, int] | None = None,
                       min_images: int = 1, allow_empty: bool = False) -> list[Path]:
    """The images of `folder`, after checking each decodes and all have one size.

    expected_size (width, height): the site's camera size. InputError with what to do
    for a missing folder, an empty folder, a corrupt image or a size mismatch."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"{what} folder not found: {folder}")
    if not folder.is_dir():
        raise InputError(f"{what} path is not a folder: {folder}")
    paths = list_images(folder)
    if not paths and allow_empty:
        return []
    if len(paths) < min_images:
        have = "no images" if not paths else f"only {len(paths)} image(s)"
        raise InputError(f"{what} folder {folder} holds {have} ({'/'.join(s[1:] for s in IMAGE_SUFFIXES)}); "
                         f"need at least {min_images}")
    first = None
    for p in paths:
        size = image_size(p)
        if expected_size is not None and tuple(size) != tuple(expected_size):
            raise InputError(f"image {p} is {size[0]}x{size[1]} but this site's camera is "
                             f"{expected_size[0]}x{expected_size[1]}; resize the images or create a new site")
        if first is None:
            first = size
        elif size != first:
            raise InputError(f"image {p} is {size[0]}x{size[1]} but {paths[0].name} is {first[0]}x{first[1]}; "
                             "all images of a capture must have one size")
    return paths


# ---------------------------------------------------------------------------------------
# the campaign store
# ---------------------------------------------------------------------------------------
def open_store(root: str | Path):
    from storage import CampaignStore

    return CampaignStore(root)


def open_site(root: str | Path, site_id: str, create: bool = False, name: str | None = None):
    store = open_store(root)
    if create:
        return store.open_or_create_site(site_id, name=name)
    return store.site(site_id)


def flow_lock(site, owner: str | None = None):
    """The lock that admits one flow per site (next to the store's writer lock)."""
    from storage import SiteLock

    return SiteLock(site.campaign.lock_dir / f"{site.id}.flow.lock", site.id, owner=owner)


def check_site_free(site) -> None:
    """StoreError now when a flow or another writer holds the site."""
    with flow_lock(site, "check"), site.writing(owner="check"):
        pass


def site_camera(site) -> Camera:
    """The intrinsics of the site's camera (identity pose) as recorded by the survey."""
    cams = site.view().cameras()
    if not cams:
        raise StoreError(f"site {site.id!r} has no camera model yet; run the reference survey first "
                         "(oscd site create)")
    return cams.get("default") or next(iter(cams.values()))


def reference_snapshot(site, round: int) -> str:
    """The snapshot a round starts from: the site as tagged after round-1."""
    from storage import round_tag

    done = site.completed_rounds()
    if 0 not in done:
        raise StoreError(f"site {site.id!r} has no reference scene; run the reference survey first "
                         "(oscd site create)")
    if round - 1 not in done:
        raise StoreError(f"site {site.id!r}: round {round} needs round {round - 1} to be complete "
                         f"(completed: {done})")
    return site.repo.lookup_tag(round_tag(round - 1))


def next_round(site) -> int:
    return max(site.completed_rounds(), default=0) + 1


# ---------------------------------------------------------------------------------------
# reference survey
# ---------------------------------------------------------------------------------------
def reconstruct_cameras(images_dir: str, colmap_dir: str | None, workdir: str, sfm_preset: str = "cpu"
                        ) -> ReferenceCameras:
    """Step 1: pinhole cameras of the reference images (the reference stage's step 1)."""
    return reference_cameras(images_dir, workdir, colmap_dir, sfm_preset)


def train_reference_scene(cams: ReferenceCameras, train_preset: str | Mapping = "cpu"):
    """Step 2: the reference 3DGS trained on the reference images (a TrainResult).

    train_preset: a TrainConfig preset name or {"preset": name, **overrides}."""
    from oscd_core.recon.train import TrainConfig

    spec = {"preset": train_preset} if isinstance(train_preset, str) else dict(train_preset)
    config = _with_overrides(TrainConfig.preset(spec.pop("preset", "cpu")), spec)
    result = train_gaussians(cams, config)
    log.info("reference 3DGS: %d Gaussians, PSNR train %.2f held-out %s in %.1f s", len(result.gaussians),
             result.psnr_train, "n/a" if result.psnr_heldout is None else f"{result.psnr_heldout:.2f}",
             result.seconds)
    return result


def build_reference_pose_index(cams: ReferenceCameras, pose_preset: str = "cpu"):
    """Step 3: the pose index (XFeat + triangulation) of the reference images."""
    return build_index(cams, pose_preset)


def commit_reference(site, train, index, cams: ReferenceCameras, flow_run_id: str | None, cfg_hash: str,
                     timings: Mapping[str, float] | None = None) -> str:
    """Step 4: one commit of the reference scene + pose index, tagged round-000."""
    if 0 in site.completed_rounds():
        raise StoreError(f"site {site.id!r} already has a reference survey (tag round-000); "
                         "run inspection rounds on it or create a new site")
    first = cams.cameras[cams.names[0]]
    default = Camera(first.fx, first.fy, first.cx, first.cy, first.width, first.height)
    with site.stage(SURVEY_STAGE, 0, flow_run_id=flow_run_id, config_hash=cfg_hash, complete_round=True) as tx:
        tx.write_reference(gaussians=train.gaussians, pose_index=index.to_arrays(),
                           pose_index_attrs=index.summary())
        tx.set_site(cameras={"default": default}, survey={
            "images_dir": cams.images_dir, "images": len(cams.cameras), "cameras_from": cams.source,
            "gaussians": len(train.gaussians), "psnr_train": float(train.psnr_train),
            "psnr_heldout": None if train.psnr_heldout is None else float(train.psnr_heldout),
            "iterations": int(train.iterations), "timings_s": dict(timings or {}),
        })
    return tx.snapshot_id


# ---------------------------------------------------------------------------------------
# inspection round
# ---------------------------------------------------------------------------------------
def load_reference(site, snapshot: str):
    """The reference Gaussians and PoseIndex of a snapshot."""
    from oscd_core.pose import PoseIndex

    view = site.view(snapshot=snapshot)
    arrays, _ = view.pose_index()
    return view.reference_splat(), PoseIndex.from_arrays(arrays)


def _change_config(preset: str | Mapping, keep_cues: bool = False):
    """A ChangeConfig from a preset name or {"preset": name, **overrides}."""
    from oscd_core.change import ChangeConfig

    spec = {"preset": preset} if isinstance(preset, str) else dict(preset)
    cfg = _with_overrides(ChangeConfig.preset(spec.pop("preset", "cpu")), spec)
    return cfg.model_copy(update={"keep_cues": True}) if keep_cues else cfg


def _deep_merge(base: dict, over: Mapping) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def _with_overrides(config: BaseModel, overrides: Mapping) -> BaseModel:
    """A copy of a pydantic config with (nested) field overrides, validated."""
    if not overrides:
        return config
    try:
        return type(config).model_validate(_deep_merge(config.model_dump(), overrides))
    except ValueError as exc:
        raise InputError(f"invalid {type(config).__name__} override {dict(overrides)}: {exc}") from None


def _fit_mask(mask: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
    """A frame's mask at the frame's full size (the detector may work on a smaller copy)."""
    if mask is None:
        return np.zeros(shape, bool)
    mask = np.asarray(mask, bool)
    if mask.shape != tuple(shape):
        import cv2

        mask = cv2.resize(mask.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    return mask


def _fit_cue(cue: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    if cue is None:
        return None
    cue = np.asarray(cue, np.float32)
    if cue.shape != tuple(shape):
        import cv2

        cue = cv2.resize(cue, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
    return cue.astype(np.float16)


def iter_frames(source: FrameSource, camera: Camera) -> Iterator[Frame]:
    """The frames of a source, in arrival order; stops at the marker, count or timeout."""
    from oscd_core.change import frames_from_folder

    kwargs: dict[str, Any] = {"watch": source.watch, "stop_marker": source.stop_marker}
    if source.timeout is not None:
        kwargs["timeout"] = source.timeout
    n = 0
    for frame in frames_from_folder(source.folder, camera, **kwargs):
        yield frame
        n += 1
        if source.count is not None and n >= source.count:
            return


@dataclass
class OnlineOutcome:
    """What the online stage leaves for post-refinement and the round commit."""

    round: int
    names: list[str]
    status: dict[str, str]                     # name -> ok | unlocalised | unreadable
    state: Any                                 # the detector's ChangeState (picklable)
    timings_ms: dict[str, float] = field(default_factory=dict)   # mean per module
    seconds: float = 0.0
    snapshot_id: str | None = None

    @property
    def frames(self) -> int:
        return sum(1 for s in self.status.values() if s != "unreadable")

    @property
    def localised(self) -> int:
        return sum(1 for s in self.status.values() if s == "ok")


def detect_round(site, round: int, snapshot: str, source: FrameSource, config: RoundConfig,
                 flow_run_id: str | None = None, progress=None) -> OnlineOutcome:
    """Online detection over a round's frames as they arrive, masks committed in batches.

    One long-running stage (never one task per frame). An unlocalised frame gets an
    empty mask and camera None; an unreadable one is logged and skipped."""
    from oscd_core.change import OnlineDetector

    reference, index = load_reference(site, snapshot)
    camera = site_camera(site)
    detector = OnlineDetector(reference, index, _change_config(config.change, keep_cues=config.store_cues))
    h, w = camera.height, camera.width
    status: dict[str, str] = {}
    names: list[str] = []
    totals: dict[str, float] = {}
    t0 = time.perf_counter()
    with site.round_writer(round, (h, w), flow_run_id=flow_run_id, config_hash=config_hash(config),
                           batch_frames=config.batch_frames, stage=DETECT_STAGE) as writer:
        for frame in iter_frames(source, camera):
            res = detector.process(frame)
            status[res.name] = res.status
            if res.status == "unreadable":
                log.warning("round %d: frame %s is unreadable; skipped", round, res.name)
                continue
            names.append(res.name)
            for k, v in (res.timings_ms or {}).items():
                totals[k] = totals.get(k, 0.0) + float(v)
            cam = res.camera if res.status == "ok" else None
            if cam is not None and (cam.width, cam.height) != (w, h):
                cam = cam.resized(w, h)
            cue = (res.cues or {}).get("combined") if config.store_cues else None
            if config.store_cues and cue is None:
                cue = np.zeros((h, w), np.float16)
            writer.add(res.name, cam, _fit_mask(res.mask, (h, w)), cue=_fit_cue(cue, (h, w)))
            detector.cues.clear()      # kept by keep_cues; the store has them now
            detector.images.clear()
            if progress is not None:
                progress(len(names), res)
        if not names:
            raise InputError(f"round {round} of site {site.id!r}: no readable frames arrived from {source.folder}")
        seconds = time.perf_counter() - t0
        timings = {k: v / len(names) for k, v in totals.items()}
        metrics = {"frames": len(names), "localised": sum(s == "ok" for s in status.values()),
                   "unreadable": sum(s == "unreadable" for s in status.values()),
                   "online_fps": len(names) / max(seconds, 1e-9)}
        writer.close(metrics=metrics, timings={"online_ms_per_frame": timings, "online_s": seconds})
    return OnlineOutcome(round, names, status, detector.state, timings, seconds, writer.snapshot_id)


def refine_round(site, snapshot: str, outcome: OnlineOutcome, config: RoundConfig) -> dict[str, np.ndarray]:
    """Post-refinement: continue the fusion on all frames, refined masks by frame name."""
    from oscd_core.change import OnlineDetector

    reference, index = load_reference(site, snapshot)
    detector = OnlineDetector(reference, index, _change_config(config.change))
    detector.state = outcome.state
    masks = detector.refine(config.refine_steps)
    h, w = site.view().round_info(outcome.round).image_size
    return {str(k): _fit_mask(v, (h, w)) for k, v in masks.items()}


def score_round(masks: Mapping[str, np.ndarray], gt_dir: str | None) -> dict[str, Any]:
    """Mean IoU/F1 of a round's masks against the GT masks of `gt_dir` (by stem), scored by
    `oscd_core.metrics.evaluate_masks`: every GT mask counts, a frame without a mask is empty."""
    if not gt_dir or not Path(gt_dir).is_dir():
        return {}
    gt = load_gt_masks(gt_dir)
    if not gt:
        return {}
    s = evaluate_masks(masks, gt)
    return {"miou": s["miou"], "f1": s["f1"], "evaluated": s["n_images"],
            "per_frame": {n: {"iou": v["iou"], "f1": v["f1"]} for n, v in s["per_image"].items()}}


def commit_round(site, round: int, outcome: OnlineOutcome, refined: Mapping[str, np.ndarray],
                 source: FrameSource, flow_run_id: str | None, cfg_hash: str,
                 timings: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The round's last commit: refined masks, metrics vs GT (when known), timings; tag round-NNN."""
    if round in site.completed_rounds():
        raise StoreError(f"round {round} of site {site.id!r} is already complete; run round "
                         f"{next_round(site)} instead")
    view = site.view()
    stored = view.frames(round)["names"].tolist()
    h, w = view.round_info(round).image_size
    missing = [n for n in stored if n not in refined]
    if missing:
        log.warning("round %d: no refined mask for %d frame(s) (%s); keeping their online masks", round,
                    len(missing), ", ".join(missing[:3]))
    block = np.stack([refined[n] if n in refined else view.masks(round, i, "online")
                      for i, n in enumerate(stored)]) if stored else np.zeros((0, h, w), bool)
    online = {n: view.masks(round, i, "online") for i, n in enumerate(stored)}
    metrics: dict[str, Any] = {"frames": len(stored), "localised": outcome.localised,
                               "inputs": {"frames_dir": source.folder, "gt_dir": source.gt_dir}}
    scores_online = score_round(online, source.gt_dir)
    scores_refined = score_round(dict(zip(stored, block)), source.gt_dir)
    if scores_refined:
        metrics.update({"f1": scores_refined["f1"], "miou": scores_refined["miou"],
                        "f1_online": scores_online["f1"], "miou_online": scores_online["miou"],
                        "evaluated": scores_refined["evaluated"],
                        "per_frame": {n: {"online": scores_online["per_frame"][n], "refined": s}
                                      for n, s in scores_refined["per_frame"].items()}})
    with site.stage(REFINE_STAGE, round, flow_run_id=flow_run_id, config_hash=cfg_hash, complete_round=True) as tx:
        if len(stored):
            tx.write_masks("refined", block, 0)
        tx.set_metrics(metrics)
        if timings:
            tx.set_timings(dict(timings))
    metrics["snapshot_id"] = tx.snapshot_id
    return metrics
