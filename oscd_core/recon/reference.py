"""The reference stage: R_ref from a reference capture (METHOD.md §1–2).

images (or a given COLMAP model) → pinhole cameras → trained 3DGS → pose index. One
distortion policy: a distorted model (given or from SfM) is undistorted to PINHOLE with
pycolmap, and the undistorted images are what every later stage reads.

The sub-steps are plain functions that the survey flow's tasks call one by one (each
cached): `reference_cameras`, `train_gaussians`, `build_index`. `build_reference` runs
them all with an on-disk cache (`<cache>/sfm/`, `reference.ply`, `pose_index.npz`,
`reference.json`), as `oscd reconstruct`, `oscd detect` and `oscd bench detect` use it.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera, undistort_colmap_model
from ..errors import InputError
from ..gaussians import Gaussians
from ..io import list_images, read_colmap_model, read_image
from ..pose import PoseConfig, PoseIndex, build_pose_index
from .sfm import SfMConfig, run_sfm
from .train import TrainConfig, TrainResult, train_reference

log = logging.getLogger(__name__)


@dataclass
class ReferenceCameras:
    """The reference capture's pinhole cameras (by image name), sparse points and the
    folder of the images the cameras describe (undistorted copies when undistortion ran)."""

    cameras: dict[str, Camera]
    points: np.ndarray
    colors: np.ndarray
    images_dir: str
    source: str                  # "sfm" or "colmap"
    num_input_images: int = 0
    seconds: float = 0.0

    @property
    def names(self) -> list[str]:
        return sorted(self.cameras)

    def paths(self) -> list[Path]:
        return [Path(self.images_dir) / n for n in self.names]

    # `seconds` is left out of the pickled state: downstream stages are cached on this
    # object's hash, which must not change with how long SfM took.
    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "seconds"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update({"seconds": 0.0, **state})


@dataclass
class ReferenceScene:
    """R_ref: the trained Gaussians, the reference cameras and images (by name), a summary."""

    gaussians: Gaussians
    cameras: dict[str, Camera] = field(default_factory=dict)
    images: dict[str, Path] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def _as(config, cls, preset_name: str):
    return config if isinstance(config, cls) else cls.preset(config or preset_name)


def reference_cameras(images_dir: str | Path, workdir: str | Path, colmap_dir: str | Path | None = None,
                      sfm: SfMConfig | str = "cpu") -> ReferenceCameras:
    """Step 1: pinhole cameras of the reference images, from `colmap_dir` (undistorted into
    `workdir/undistorted` when it has lens distortion) or by SfM in `workdir/sfm`.
    Only the model's images present in the image folder are kept (at least 2)."""
    images_dir, workdir = Path(images_dir), Path(workdir)
    if not images_dir.is_dir():
        raise InputError(f"image folder not found: {images_dir}")
    t0 = time.perf_counter()
    if colmap_dir is None:
        model = run_sfm(images_dir, workdir / "sfm", _as(sfm, SfMConfig, "cpu"))
        model_images, source, n_input = Path(model.images_dir or images_dir), "sfm", model.num_input_images
    else:
        colmap_dir = Path(colmap_dir)
        if not colmap_dir.is_dir():
            raise InputError(f"COLMAP model folder not found: {colmap_dir}")
        model = read_colmap_model(colmap_dir, workdir / "model_clean")
        model_images, source, n_input = images_dir, "colmap", len(list_images(images_dir))
        if model.distorted:
            log.info("the COLMAP model %s has lens distortion: undistorting to PINHOLE", colmap_dir)
            model, model_images = undistort_colmap_model(colmap_dir, images_dir, workdir / "undistorted")
    cams = {n: c for n, c in model.cameras.items() if (Path(model_images) / n).is_file()}
    if len(cams) < len(model.cameras):
        log.warning("%d image(s) of the COLMAP model are not in %s: left out",
                    len(model.cameras) - len(cams), model_images)
    if len(cams) < 2:
        raise InputError(f"the COLMAP model describes {len(cams)} of the images in {model_images}; "
                         "give the model of these images (at least 2)")
    return ReferenceCameras(cams, np.asarray(model.points), np.asarray(model.colors), str(model_images), source,
                            n_input, time.perf_counter() - t0)


def train_gaussians(cams: ReferenceCameras, config: TrainConfig | str = "cpu", progress: bool = True) -> TrainResult:
    """Step 2: the reference 3DGS trained on the reference images from the sparse points."""
    if len(cams.points) == 0:
        raise InputError(f"the reference model of {cams.images_dir} has no 3D points to initialise 3DGS from")
    images = [read_image(p) for p in cams.paths()]
    result = train_reference(images, [cams.cameras[n] for n in cams.names], cams.points, cams.colors,
                             _as(config, TrainConfig, "cpu"), progress=progress)
    result.gaussians = result.gaussians.detach()
    return result


def build_index(cams: ReferenceCameras, config: PoseConfig | str = "cpu") -> PoseIndex:
    """Step 3: the pose index (XFeat + triangulation) of the reference images."""
    return build_pose_index([str(p) for p in cams.paths()], [cams.cameras[n] for n in cams.names],
                            _as(config, PoseConfig, "cpu"), cams.names)


def build_reference(images_dir: str | Path, cache_dir: str | Path, colmap_dir: str | Path | None = None,
                    sfm: SfMConfig | str = "cpu", train: TrainConfig | str = "cpu", pose: PoseConfig | str = "cpu",
                    reference_ply: str | Path | None = None, rebuild: bool = False,
                    progress: bool = True) -> tuple[ReferenceScene, PoseIndex]:
    """The whole reference stage, each product cached in `cache_dir` (reference.ply,
    pose_index.npz, reference.json; SfM in sfm/). `reference_ply` skips training."""
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    info_path = cache / "reference.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() and not rebuild else {}

    cams = reference_cameras(images_dir, cache, colmap_dir, sfm)
    if cams.source == "sfm":
        info["sfm_s"] = info.get("sfm_s", cams.seconds)
    info.update({"images_input": cams.num_input_images, "images_registered": len(cams.cameras),
                 "sparse_points": int(len(cams.points)), "cameras_from": cams.source})

    ply = cache / "reference.ply"
    if reference_ply is not None:
        gaussians = Gaussians.load_ply(reference_ply)
    elif ply.is_file() and not rebuild:
        gaussians = Gaussians.load_ply(ply)
    else:
        tcfg = _as(train, TrainConfig, "cpu")
        res = train_gaussians(cams, tcfg, progress)
        gaussians = res.gaussians
        gaussians.save_ply(ply)
        first = cams.cameras[cams.names[0]]
        s = min(1.0, tcfg.max_side / max(first.width, first.height))
        info.update({"train_s": res.seconds, "psnr_train": res.psnr_train, "psnr_heldout": res.psnr_heldout,
                     "n_gaussians": len(gaussians), "iterations": res.iterations,
                     "train_resolution": [max(1, round(first.width * s)), max(1, round(first.height * s))]})

    idx_path = cache / "pose_index.npz"
    if idx_path.is_file() and not rebuild:
        with np.load(idx_path, allow_pickle=False) as z:
            index = PoseIndex.from_arrays(dict(z))
    else:
        t0 = time.perf_counter()
        index = build_index(cams, pose)
        np.savez(idx_path, **index.to_arrays())
        info["pose_index_s"] = time.perf_counter() - t0
    info_path.write_text(json.dumps(info, indent=1))
    scene = ReferenceScene(gaussians, dict(cams.cameras), dict(zip(cams.names, cams.paths())), info)
    return scene, index
