"""Structure from motion for the reference capture with pycolmap (METHOD.md §1, step 1).

SIFT extraction, exhaustive matching (sequential for long captures), incremental
mapping; the largest model is kept and undistorted to PINHOLE when its camera has
lens distortion, so every later stage sees pinhole cameras. One entry: `run_sfm`.
"""

from __future__ import annotations

import logging
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field
from tqdm.auto import tqdm

from ..camera import ColmapModel, read_colmap_model, undistort_colmap_model
from ..errors import InputError, ReconstructionError
from ..config import preset_values
from ..io import list_images

log = logging.getLogger(__name__)

class SfMConfig(BaseModel):
    """Settings of the pycolmap SfM stage."""

    single_camera: bool = Field(True, description="all images share one set of intrinsics")
    camera_model: str = Field("SIMPLE_RADIAL", description="COLMAP camera model estimated before undistortion")
    max_image_size: int = Field(1600, description="SIFT runs on images downscaled to this longer side (-1: full)")
    max_num_features: int = Field(8192, description="SIFT features per image")
    matcher: Literal["auto", "exhaustive", "sequential"] = "auto"
    exhaustive_max_images: int = Field(150, description="'auto' matches exhaustively up to this many images")
    sequential_overlap: int = Field(10, description="neighbours matched per image by the sequential matcher")
    min_registered: int = Field(3, description="fewer registered images is a failed reconstruction")
    undistort: bool = Field(True, description="undistort to PINHOLE when the model has distortion")
    num_threads: int = -1
    use_gpu: bool = False
    seed: int = 0
    colmap_log_level: int = Field(2, description="glog level of pycolmap (0 info, 1 warning, 2 error)")

    @classmethod
    def preset(cls, name: str) -> "SfMConfig":
        return cls(**preset_values(SFM_PRESETS, name, "SfM"))


SFM_PRESETS: dict[str, dict] = {
    # 2-core CPU: SIFT at 1600 px, 8k features
    "cpu": {"max_image_size": 1600, "max_num_features": 8192, "use_gpu": False},
    # GPU: full-resolution SIFT with more features, CUDA extraction/matching where pycolmap has it
    "gpu": {"max_image_size": 3200, "max_num_features": 16384, "use_gpu": True},
}


@dataclass
class SfMModel(ColmapModel):
    """The SfM reconstruction (pinhole after undistortion) with the folder of the images
    its cameras describe (the undistorted copies when undistortion ran)."""

    images_dir: Path | None = None
    num_input_images: int = 0
    seconds: float = 0.0


@contextmanager
def _colmap_log_level(level: int):
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def run_sfm(images_dir: str | Path, workdir: str | Path, config: SfMConfig | None = None) -> SfMModel:
    """Reconstruct the cameras and sparse points of the images in `images_dir`.

    Writes the COLMAP database and models under `workdir` (re-running starts afresh)
    and returns the largest model, undistorted to PINHOLE when needed."""
    import pycolmap

    config = config or SfMConfig()
    images_dir, workdir = Path(images_dir), Path(workdir)
    if not images_dir.is_dir():
        raise InputError(f"image folder not found: {images_dir}")
    names = [p.name for p in list_images(images_dir)]
    if not names:
        raise ReconstructionError(f"no images (jpg/png/tif) in {images_dir}: nothing to reconstruct")
    if len(names) < config.min_registered:
        raise ReconstructionError(f"{len(names)} images in {images_dir}: SfM needs at least "
                                  f"{config.min_registered}; add overlapping photos")
    workdir.mkdir(parents=True, exist_ok=True)
    db = workdir / "database.db"
    sparse = workdir / "sparse"
    for stale in (db, sparse, workdir / "undistorted"):
        if stale.is_dir():
            shutil.rmtree(stale)
        elif stale.exists():
            stale.unlink()
    sparse.mkdir()
    t0 = time.perf_counter()
    device = pycolmap.Device.cuda if config.use_gpu else pycolmap.Device.cpu

    with _colmap_log_level(config.colmap_log_level):
        log.info("SfM: SIFT on %d images from %s", len(names), images_dir)
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = config.camera_model
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = config.max_image_size
        extraction.num_threads = config.num_threads
        extraction.sift.max_num_features = config.max_num_features
        camera_mode = pycolmap.CameraMode.SINGLE if config.single_camera else pycolmap.CameraMode.AUTO
        pycolmap.extract_features(db, images_dir, image_names=names, camera_mode=camera_mode,
                                  reader_options=reader, extraction_options=extraction, device=device)

        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = config.num_threads
        method = config.matcher
        if method == "auto":
            method = "exhaustive" if len(names) <= config.exhaustive_max_images else "sequential"
        log.info("SfM: %s matching", method)
        if method == "exhaustive":
            pycolmap.match_exhaustive(db, matching_options=matching, device=device)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = config.sequential_overlap
            pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=device)

        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = config.num_threads
        options.random_seed = config.seed
        bar = tqdm(total=len(names), desc="SfM: registering", unit="img", leave=False)
        try:
            models = pycolmap.incremental_mapping(db, images_dir, sparse, options,
                                                  next_image_callback=lambda: bar.update(1))
        except Exception as exc:
            raise ReconstructionError(f"incremental mapping failed on {images_dir}: {exc}") from exc
        finally:
            bar.close()

        if not models:
            raise ReconstructionError(f"SfM registered no images of {images_dir}: the photos do not "
                                      "overlap enough (need shared texture between neighbouring views)")
        key, rec = max(models.items(), key=lambda kv: kv[1].num_reg_images())
        n_reg = rec.num_reg_images()
        log.info("SfM: largest of %d model(s) registers %d/%d images, %d points, reprojection error %.2f px",
                 len(models), n_reg, len(names), rec.num_points3D(), rec.compute_mean_reprojection_error())
        if n_reg < config.min_registered:
            raise ReconstructionError(f"SfM registered only {n_reg} of {len(names)} images of {images_dir} "
                                      f"(need {config.min_registered}); add overlapping photos")
        best = workdir / "sparse_best"
        if best.exists():
            shutil.rmtree(best)
        best.mkdir()
        rec.write(best)

        model = read_colmap_model(best)
        model_images = images_dir
        if model.distorted and config.undistort:
            log.info("SfM: undistorting to PINHOLE")
            model, model_images = undistort_colmap_model(best, images_dir, workdir / "undistorted")

    seconds = time.perf_counter() - t0
    log.info("SfM done in %.1f s", seconds)
    return SfMModel(model.cameras, model.points, model.colors, model.distorted, model.path,
                    images_dir=Path(model_images), num_input_images=len(names), seconds=seconds)
