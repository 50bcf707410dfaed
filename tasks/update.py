"""The scene-update stage of a round (METHOD.md §5; issue 11): the change-guided update
of the round's reference splat (`oscd_core.update.update_scene`) from the round's
localised frames and refined masks, plus a held-out frame scored on the result.

Plain functions, no Prefect: `update_round` computes (it writes nothing, so a failed
update leaves the store as detection left it); `commit_round` writes the result by
Gaussian id with the round's last commit (`stage: update`, tag round-NNN).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from oscd_core.camera import Camera
from oscd_core.errors import InputError
from oscd_core.gaussians import Gaussians
from oscd_core.io import read_image
from oscd_core.metrics import psnr
from oscd_core.pose import PoseIndex
from oscd_core.recon.train import resize_view
from oscd_core.render import rasterize
from oscd_core.update import UpdateConfig, update_scene

from .settings import FrameSource
from .store import site_camera

log = logging.getLogger(__name__)

#: site attribute holding the id high-water mark: every id below it was used by some round
NEXT_ID_ATTR = "next_gaussian_id"


@dataclass
class RoundUpdate:
    """What the update stage leaves for the round's commit."""

    gaussians: Gaussians
    removed: int
    added: int
    adapted: int
    reshaped: int
    next_id: int
    seconds: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    heldout: str | None = None                 # name of the held-out frame (used by no training step)
    psnr_heldout: float | None = None          # PSNR of the updated scene there (update's working size)
    psnr_heldout_before: float | None = None   # the reference's PSNR there

    def metrics(self) -> dict[str, Any]:
        return {"removed": self.removed, "added": self.added, "adapted": self.adapted, "reshaped": self.reshaped,
                "gaussians": len(self.gaussians), "next_id": self.next_id, "heldout": self.heldout,
                "psnr_heldout": self.psnr_heldout, "psnr_heldout_before": self.psnr_heldout_before,
                "seconds": self.seconds.get("total"), "rule": self.info.get("rule"),
                "train_frames": self.info.get("train_frames"),
                "moved": sum(bool(m.get("accepted")) for m in self.info.get("moved_objects", ()))}


def update_config(spec: str | Mapping) -> UpdateConfig:
    """An UpdateConfig from a preset name or {"preset": name, "key": value, ...}."""
    from oscd_core.config import apply_overrides

    spec = {"preset": spec} if isinstance(spec, str) else dict(spec)
    return apply_overrides(UpdateConfig.preset(spec.pop("preset", "cpu")), spec)


#: the localised frame (0-based) a round's update holds out, for the PSNR in the history and the
#: report's picture: one frame only, so the update learns from every other frame of the round
#: (holding out every 5th left 20 frames of 25; with 24, round 3 of three 3-round dev campaigns
#: moved by +0.018, −0.003 and +0.006 F1: README "Scene update", session 15)
HELDOUT_POSITION = 4


def heldout_indices(n: int, position: int = HELDOUT_POSITION) -> list[int]:
    """The frame held out of the update: the `position`-th of `n` (the last one in a shorter
    round); none when `position` is negative or there is one frame."""
    if position < 0 or n < 2:
        return []
    return [min(position, n - 1)]


def frame_cameras(frames: Mapping[str, np.ndarray]) -> list[Camera | None]:
    """The stored camera of each frame of a round (None where unlocalised)."""
    out = []
    for i in range(len(frames["names"])):
        pose = frames["poses"][i]
        if not bool(frames["localised"][i]) or not np.isfinite(pose).all():
            out.append(None)
            continue
        w, h = (int(v) for v in frames["sizes"][i])
        out.append(Camera.from_K(frames["intrinsics"][i], w, h, pose[:3, :3], pose[:3, 3]))
    return out


def _frame_path(folder: str, name: str):
    from oscd_core.io import list_images

    for p in list_images(folder):
        if p.stem == name or p.name == name:
            return p
    raise InputError(f"update: frame {name!r} is no longer in {folder}; the update needs the round's images")


def reference_cameras(site, snapshot: str) -> list[Camera]:
    """The survey's camera poses (for the update's replay of reference views)."""
    arrays, _ = site.view(snapshot=snapshot).pose_index()
    index = PoseIndex.from_arrays(arrays)
    base = site_camera(site)
    cams = []
    for intr, pose in zip(index.intrinsics, index.poses):
        fx, fy, cx, cy, w, h = (float(v) for v in intr)
        cams.append(Camera(fx, fy, cx, cy, int(w), int(h), pose[:3, :3].copy(), pose[:3, 3].copy()))
    return cams or [base]


def update_round(site, round: int, snapshot: str, refined: Mapping[str, np.ndarray], source: FrameSource,
                 config: str | Mapping = "cpu", heldout_position: int = HELDOUT_POSITION,
                 progress: bool = False) -> RoundUpdate:
    """The change-guided update of the site's splat at `snapshot` (the site as round-1
    left it) with round `round`'s localised frames and refined masks. Writes nothing."""
    cfg = update_config(config)
    view = site.view()
    frames = view.frames(round)
    names = [str(n) for n in frames["names"]]
    cams = frame_cameras(frames)
    usable = [i for i, c in enumerate(cams) if c is not None]
    if not usable:
        raise InputError(f"round {round}: no localised frame; nothing to update the scene from")
    ref_view = site.view(snapshot=snapshot)
    reference = ref_view.reference_splat()
    next_id = max(int(ref_view.info().attrs.get(NEXT_ID_ATTR, 0)), reference.next_id())
    held = [usable[j] for j in heldout_indices(len(usable), heldout_position)]
    train = [i for i in usable if i not in held]
    images = {i: read_image(_frame_path(source.folder, names[i])) for i in usable}
    t0 = time.perf_counter()
    result = update_scene(reference, [(images[i], cams[i]) for i in train],
                          [refined.get(names[i]) for i in train], cfg, next_id=next_id,
                          reference_cameras=reference_cameras(site, snapshot), progress=progress)
    seconds = dict(result.seconds)
    seconds["total"] = round_s = time.perf_counter() - t0
    score_after = score_before = None
    heldout = names[held[0]] if held else None
    if held:
        after, before = [], []
        for i in held:
            img, cam = resize_view(images[i], cams[i], cfg.max_side)
            img = img.numpy() if isinstance(img, torch.Tensor) else img
            with torch.no_grad():
                after.append(psnr(rasterize(result.gaussians, cam, backend=cfg.backend).color.clamp(0, 1), img))
                before.append(psnr(rasterize(reference, cam, backend=cfg.backend).color.clamp(0, 1), img))
        score_after, score_before = float(np.mean(after)), float(np.mean(before))
    log.info("round %d: scene update in %.1f s (%d removed, %d added); held-out PSNR %s", round, round_s,
             len(result.removed_ids), len(result.added_ids),
             "n/a" if score_after is None else f"{score_after:.2f} dB (reference {score_before:.2f} dB)")
    return RoundUpdate(result.gaussians, len(result.removed_ids), len(result.added_ids), len(result.adapted_ids),
                       len(result.reshaped_ids), int(result.next_id), seconds,
                       {**result.info, "train_frames": len(train), "heldout_frames": len(held)},
                       heldout, score_after, score_before)
