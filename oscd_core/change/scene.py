"""Scenes on disk for change detection: the PASLCD-online layout (ARCHITECTURE.md,
"Data on disk") and building the reference a round is compared with (METHOD.md §1–2).

`SceneLayout.from_dir` finds the reference/inference images, optional COLMAP models
and GT masks; `build_reference` runs SfM (or reads a given model), trains the
reference 3DGS (or loads a PLY) and builds the pose index, caching each product in a
folder so a benchmark re-runs cheaply.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera, ColmapModel, read_colmap_model
from ..errors import InputError
from ..gaussians import Gaussians

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff"}
_NP_REPR = re.compile(r"np\.float(?:64|32)\(([^()]*)\)")


def list_images(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def read_model(path: str | Path, scratch: str | Path | None = None) -> ColmapModel:
    """`read_colmap_model`, tolerating text models whose numbers were written as
    `np.float64(x)` (numpy ≥ 2 repr): those are cleaned into `scratch` and read from there."""
    path = Path(path)
    try:
        return read_colmap_model(path)
    except InputError:
        txt = path / "images.txt"
        if not txt.is_file() or "np.float" not in txt.read_text()[:4000]:
            raise
    dst = Path(scratch) if scratch is not None else path.parent / f".{path.name}.clean"
    dst.mkdir(parents=True, exist_ok=True)
    for f in path.iterdir():
        if f.suffix == ".txt":
            (dst / f.name).write_text(_NP_REPR.sub(r"\1", f.read_text()))
    log.warning("%s: numbers written as np.float64(...); read a cleaned copy in %s", path, dst)
    model = read_colmap_model(dst)
    model.path = path
    return model


@dataclass
class SceneLayout:
    """Where the parts of a PASLCD-online scene are."""

    root: Path
    reference_images: Path
    inference_images: Path
    reference_model: Path | None = None      # COLMAP model of the reference (sparse/0 or sparse_gt)
    inference_model: Path | None = None      # calibration (and GT poses, never used as input) of the frames
    gt_masks: Path | None = None

    @classmethod
    def from_dir(cls, root: str | Path, colmap: str | Path | None = None, use_gt_poses: bool = True) -> "SceneLayout":
        root = Path(root)
        ref, inf = root / "reference_scene", root / "inference_scene"
        if not (ref / "images").is_dir() or not (inf / "images").is_dir():
            raise InputError(f"{root} is not a PASLCD-online scene: it needs reference_scene/images/ "
                             "and inference_scene/images/")
        model = None
        if colmap is not None:
            model = Path(colmap)
            if not model.is_dir():
                raise InputError(f"--colmap {model}: no such folder")
        elif (ref / "sparse" / "0").is_dir():
            model = ref / "sparse" / "0"
        elif use_gt_poses and (ref / "sparse_gt").is_dir():
            model = ref / "sparse_gt"
        inf_model = next((p for p in (inf / "sparse" / "0", inf / "sparse_gt") if p.is_dir()), None)
        gt = root / "gt_mask"
        return cls(root, ref / "images", inf / "images", model, inf_model, gt if gt.is_dir() else None)


def load_gt_masks(folder: str | Path) -> dict[str, np.ndarray]:
    """GT masks by image stem (PNG, > 127 = changed)."""
    import cv2

    out = {}
    for p in list_images(Path(folder)):
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            log.warning("unreadable GT mask %s: skipped", p)
            continue
        out[p.stem] = m > 127
    return out


def inference_camera(layout: SceneLayout, reference_cameras: dict[str, Camera]) -> dict[str, Camera] | Camera:
    """Intrinsics of the frames: the inference model's own calibration when present (by
    image name; poses dropped), else the first reference camera's intrinsics."""
    if layout.inference_model is not None:
        m = read_model(layout.inference_model)
        return {Path(n).stem: Camera(c.fx, c.fy, c.cx, c.cy, c.width, c.height) for n, c in m.cameras.items()}
    c = reference_cameras[sorted(reference_cameras)[0]]
    return Camera(c.fx, c.fy, c.cx, c.cy, c.width, c.height)


@dataclass
class ReferenceScene:
    """What a round is compared with: the reference 3DGS, its cameras and images (by name)."""

    gaussians: Gaussians
    cameras: dict[str, Camera] = field(default_factory=dict)
    images: dict[str, Path] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def _load_images(paths: list[Path]) -> list[np.ndarray]:
    from ..features import load_image

    return [load_image(p) for p in paths]


def build_reference(layout: SceneLayout, cache_dir: str | Path, preset: str = "cpu", reference_ply: str | Path | None = None,
                    train_config=None, pose_config=None, rebuild: bool = False, init_scale: float | None = None):
    """Reference 3DGS + pose index of a scene, cached in `cache_dir`.

    Model: `layout.reference_model` or SfM (run_sfm); 3DGS: `reference_ply` or
    `train_reference` (initial Gaussian sizes × `init_scale` when given: smaller
    initial splats make CPU training much cheaper); pose index: `build_pose_index`
    with the model's poses.
    Returns (ReferenceScene, PoseIndex)."""
    from ..pose import PoseConfig, PoseIndex, build_pose_index

    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    info_path = cache / "reference.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() and not rebuild else {}

    # 1. cameras (a given/GT model, or SfM)
    if layout.reference_model is not None:
        model = read_model(layout.reference_model, cache / "model_clean")
        images_dir = layout.reference_images
    else:
        from ..recon.sfm import SfMConfig, run_sfm

        sfm_dir = cache / "sfm"
        t0 = time.perf_counter()
        model = run_sfm(layout.reference_images, sfm_dir, SfMConfig.preset(preset))
        images_dir = getattr(model, "images_dir", None) or layout.reference_images
        info["sfm_s"] = info.get("sfm_s", time.perf_counter() - t0)
    names = [n for n in model.names if (images_dir / n).is_file()]
    if len(names) < 2:
        raise InputError(f"{layout.root}: fewer than 2 reference images match the COLMAP model")
    cams = [model.cameras[n] for n in names]
    paths = [images_dir / n for n in names]

    # 2. the reference 3DGS
    ply = cache / "reference.ply"
    if reference_ply is not None:
        gaussians = Gaussians.load_ply(reference_ply)
    elif ply.is_file() and not rebuild:
        gaussians = Gaussians.load_ply(ply)
    else:
        try:
            from ..recon.train import train_reference
        except ImportError as exc:
            raise InputError(f"3DGS training is unavailable ({exc}); pass --reference-ply") from exc
        if len(model.points) == 0:
            raise InputError(f"{layout.root}: the COLMAP model has no 3D points to initialise 3DGS from")
        t0 = time.perf_counter()
        tcfg = train_config or preset
        init = None
        if init_scale is not None:
            from ..recon.train import TrainConfig

            tc = TrainConfig.preset(tcfg) if isinstance(tcfg, str) else tcfg
            init = Gaussians.from_points(model.points, model.colors, sh_degree=tc.sh_degree,
                                         init_opacity=tc.init_opacity, scale_factor=init_scale)
        res = train_reference(_load_images(paths), cams, model.points, model.colors, tcfg, init=init)
        gaussians = res.gaussians
        gaussians.save_ply(ply)
        info.update({"train_s": time.perf_counter() - t0, "psnr_train": getattr(res, "psnr_train", None),
                     "psnr_heldout": getattr(res, "psnr_heldout", None), "n_gaussians": len(gaussians),
                     "iterations": getattr(res, "iterations", None)})

    # 3. the pose index
    idx_path = cache / "pose_index.npz"
    if idx_path.is_file() and not rebuild:
        with np.load(idx_path, allow_pickle=False) as z:
            index = PoseIndex.from_arrays(dict(z))
    else:
        t0 = time.perf_counter()
        index = build_pose_index([str(p) for p in paths], cams, pose_config or PoseConfig.preset(preset), names)
        np.savez(idx_path, **index.to_arrays())
        info["pose_index_s"] = time.perf_counter() - t0
    info_path.write_text(json.dumps(info, indent=1))
    ref = ReferenceScene(gaussians, dict(zip(names, cams)), dict(zip(names, paths)), info)
    return ref, index


def clear_cache(cache_dir: str | Path) -> None:
    shutil.rmtree(cache_dir, ignore_errors=True)
