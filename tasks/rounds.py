"""The inspection-round stages (METHOD.md §3–4, §6): online detection over frames as they
arrive (masks committed in batches), post-refinement of the fusion state, the round's
commit with its scores against GT masks (`oscd_core.metrics.evaluate_masks`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from oscd_core.camera import Camera, Frame
from oscd_core.change import OnlineDetector, frames_from_folder
from oscd_core.change.online import refine
from oscd_core.errors import InputError, StoreError
from oscd_core.io import load_gt_masks
from oscd_core.metrics import evaluate_masks
from oscd_core.pose import PoseIndex

from .settings import FrameSource, RoundConfig, change_config, round_config_hash
from storage.schema import SPLAT_FIELDS

from .store import DETECT_STAGE, REFINE_STAGE, UPDATE_STAGE, next_round, site_camera

log = logging.getLogger(__name__)


def load_reference(site, snapshot: str):
    """The reference Gaussians and PoseIndex of a snapshot."""
    view = site.view(snapshot=snapshot)
    arrays, _ = view.pose_index()
    return view.reference_splat(), PoseIndex.from_arrays(arrays)


def _fit_mask(mask: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
    """A frame's mask at the frame's full size (the detector may work on a smaller copy)."""
    if mask is None:
        return np.zeros(shape, bool)
    mask = np.asarray(mask, bool)
    if mask.shape != tuple(shape):
        mask = cv2.resize(mask.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    return mask


def _fit_cue(cue: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray | None:
    if cue is None:
        return None
    cue = np.asarray(cue, np.float32)
    if cue.shape != tuple(shape):
        cue = cv2.resize(cue, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
    return cue.astype(np.float16)


def iter_frames(source: FrameSource, camera: Camera) -> Iterator[Frame]:
    """The frames of a source, in arrival order; stops at the marker, count or timeout."""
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

    def key(self) -> tuple:
        """What identifies this outcome for a cache key: the round, the detect commit it
        wrote and its frames' statuses."""
        return (self.round, self.snapshot_id, sorted(self.status.items()))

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
    reference, index = load_reference(site, snapshot)
    camera = site_camera(site)
    detector = OnlineDetector(reference, index, change_config(config.change, keep_cues=config.store_cues))
    h, w = camera.height, camera.width
    status: dict[str, str] = {}
    names: list[str] = []
    totals: dict[str, float] = {}
    t0 = time.perf_counter()
    with site.round_writer(round, (h, w), flow_run_id=flow_run_id, config_hash=round_config_hash(config),
                           batch_frames=config.batch_frames, stage=DETECT_STAGE) as writer:
        for res in detector.stream(iter_frames(source, camera)):   # pipelined unless change.loop.sequential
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
    # the online stage's (cached, persisted) state is not changed; None: the fusion's budget
    masks = refine(outcome.state.fork(), config.refine_steps)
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
                 timings: Mapping[str, Any] | None = None, update=None) -> dict[str, Any]:
    """The round's last commits: refined masks, metrics vs GT (when known), timings; then,
    with the scene `update` (a `tasks.update.RoundUpdate`), the updated splat written by
    Gaussian id in its own commit (`stage: update`). The last commit is tagged round-NNN."""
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
    with site.stage(REFINE_STAGE, round, flow_run_id=flow_run_id, config_hash=cfg_hash,
                    complete_round=update is None) as tx:
        if len(stored):
            tx.write_masks("refined", block, 0)
        tx.set_metrics(metrics)
        if timings:
            tx.set_timings(dict(timings))
    if update is not None:
        metrics["update"] = commit_update(site, round, update, flow_run_id, cfg_hash)
        metrics["snapshot_id"] = metrics["update"].pop("snapshot_id")
    else:
        metrics["snapshot_id"] = tx.snapshot_id
    return metrics


def commit_update(site, round: int, update, flow_run_id: str | None, cfg_hash: str) -> dict[str, Any]:
    """The scene update's commit: the splat by id (only changed chunks rewritten), the
    site's id high-water mark, the update's metrics; completes and tags the round."""
    from .update import NEXT_ID_ATTR

    record = update.metrics()
    size0 = site.disk_bytes()
    with site.stage(UPDATE_STAGE, round, flow_run_id=flow_run_id, config_hash=cfg_hash, complete_round=True) as tx:
        before = int(site.view().info().attrs.get(NEXT_ID_ATTR, 0))
        stats = tx.write_splat(update.gaussians)
        tx.set_site(**{NEXT_ID_ATTR: max(before, int(update.next_id))})
        row_bytes = sum(int(np.prod(a.shape[1:], dtype=np.int64)) * a.dtype.itemsize
                        for a in (tx.root[f"reference/splat/{n}"] for n in SPLAT_FIELDS))
        chunk_rows = int(tx.root["reference/splat/gaussian_id"].chunks[0])
        record.update({"chunks_written": stats.chunks_written, "chunks_total": stats.chunks_total,
                       "splat_written_mib": round_mib(stats.chunks_written / len(SPLAT_FIELDS) * chunk_rows
                                                      * row_bytes)})
        tx.set_metrics({"update": record})
        tx.set_timings({"update_s": update.seconds})
    return {**record, "commit_mib": round_mib(site.disk_bytes() - size0), "snapshot_id": tx.snapshot_id}


def round_mib(nbytes: float) -> float:
    return round(float(nbytes) / 2 ** 20, 3)
