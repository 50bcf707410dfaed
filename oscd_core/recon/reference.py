"""Build the reference scene R_ref from a folder of photos (METHOD.md §1, steps 1–3).

SfM with pycolmap (or a supplied COLMAP model, undistorted when needed), then 3DGS
training from the sparse points. One entry: `reconstruct_reference`; its result holds
the Gaussians (COLMAP world frame), the pinhole cameras by image name and a summary.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera, read_colmap_model, undistort_colmap_model
from ..errors import InputError
from ..features import load_image
from ..gaussians import Gaussians
from .sfm import SfMConfig, run_sfm
from .train import TrainConfig, train_reference

log = logging.getLogger(__name__)


@dataclass
class ReferenceScene:
    """R_ref: the trained Gaussians, the reference cameras and images folder, a summary."""

    gaussians: Gaussians
    cameras: dict[str, Camera]
    images_dir: Path
    summary: dict = field(default_factory=dict)


def load_model(images_dir: Path, workdir: Path, colmap_dir: Path | None, preset: str):
    """Cameras + points from SfM, or from a given COLMAP model (undistorted if needed)."""
    t0 = time.perf_counter()
    if colmap_dir is None:
        sfm = run_sfm(images_dir, workdir / "sfm", SfMConfig.preset("gpu" if preset in ("gpu", "paper") else "cpu"))
        return sfm, sfm.images_dir, sfm.num_input_images, time.perf_counter() - t0
    model = read_colmap_model(colmap_dir)
    n_input = len(model.cameras)
    if model.distorted:
        model, images_dir = undistort_colmap_model(colmap_dir, images_dir, workdir / "undistorted")
    return model, images_dir, n_input, time.perf_counter() - t0


def reconstruct_reference(images_dir: str | Path, workdir: str | Path, preset: str | TrainConfig = "cpu",
                          colmap_dir: str | Path | None = None, progress: bool = True) -> ReferenceScene:
    """SfM (or `colmap_dir`) + 3DGS training of the photos in `images_dir`."""
    images_dir, workdir = Path(images_dir), Path(workdir)
    if not images_dir.is_dir():
        raise InputError(f"image folder not found: {images_dir}")
    cfg = preset if isinstance(preset, TrainConfig) else TrainConfig.preset(preset)
    preset_name = preset if isinstance(preset, str) else "custom"
    workdir.mkdir(parents=True, exist_ok=True)
    model, model_images, n_input, sfm_seconds = load_model(
        images_dir, workdir, None if colmap_dir is None else Path(colmap_dir), preset_name)
    names = model.names
    missing = [n for n in names if not (model_images / n).is_file()]
    if missing:
        raise InputError(f"{len(missing)} images of the COLMAP model are not in {model_images} "
                         f"(first: {missing[0]})")
    images = [load_image(model_images / n) for n in names]
    cameras = [model.cameras[n] for n in names]
    result = train_reference(images, cameras, model.points, model.colors, cfg, progress=progress)
    summary = {
        "images_input": n_input,
        "images_registered": len(names),
        "sparse_points": int(len(model.points)),
        "gaussians": len(result.gaussians),
        "psnr_train": result.psnr_train,
        "psnr_heldout": result.psnr_heldout,
        "iterations": result.iterations,
        "seconds_sfm": round(sfm_seconds, 2),
        "seconds_train": round(result.seconds, 2),
        "preset": preset_name,
        "train_resolution": list(_train_size(cameras[0], cfg.max_side)),
    }
    return ReferenceScene(result.gaussians, dict(zip(names, cameras)), model_images, summary)


def _train_size(cam: Camera, max_side: int) -> tuple[int, int]:
    s = min(1.0, max_side / max(cam.width, cam.height))
    return (max(1, round(cam.width * s)), max(1, round(cam.height * s))) if s < 1 else (cam.width, cam.height)


