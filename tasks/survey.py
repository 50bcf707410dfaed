"""The reference-survey stages (METHOD.md §1–2): the steps of the one reference stage,
`oscd_core.recon.reference`, one by one so each is a cached task, then the commit."""

from __future__ import annotations

import logging
from collections.abc import Mapping

from oscd_core.camera import Camera
from oscd_core.config import apply_overrides
from oscd_core.errors import StoreError
from oscd_core.recon.reference import ReferenceCameras, build_index, reference_cameras, train_gaussians
from oscd_core.recon.train import TrainConfig

from .store import SURVEY_STAGE

log = logging.getLogger(__name__)


def reconstruct_cameras(images_dir: str, colmap_dir: str | None, workdir: str, sfm_preset: str = "cpu"
                        ) -> ReferenceCameras:
    """Step 1: pinhole cameras of the reference images (the reference stage's step 1)."""
    return reference_cameras(images_dir, workdir, colmap_dir, sfm_preset)


def train_reference_scene(cams: ReferenceCameras, train_preset: str | Mapping = "cpu"):
    """Step 2: the reference 3DGS trained on the reference images (a TrainResult).

    train_preset: a TrainConfig preset name or {"preset": name, **overrides}."""
    spec = {"preset": train_preset} if isinstance(train_preset, str) else dict(train_preset)
    config = apply_overrides(TrainConfig.preset(spec.pop("preset", "cpu")), spec)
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
