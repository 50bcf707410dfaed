"""Scenes on disk for change detection: the PASLCD-online layout (ARCHITECTURE.md,
"Data on disk"). `SceneLayout.from_dir` finds the reference/inference images, optional
COLMAP models and GT masks; `inference_camera` gives the frames' intrinsics. The
reference itself is built by `oscd_core.recon.reference.build_reference`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from ..camera import Camera
from ..errors import InputError
from ..io import read_colmap_model

log = logging.getLogger(__name__)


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


def inference_camera(layout: SceneLayout, reference_cameras: dict[str, Camera]) -> dict[str, Camera] | Camera:
    """Intrinsics of the frames: the inference model's own calibration when present (by
    image name; poses dropped), else the first reference camera's intrinsics."""
    if layout.inference_model is not None:
        m = read_colmap_model(layout.inference_model)
        return {Path(n).stem: Camera(c.fx, c.fy, c.cx, c.cy, c.width, c.height) for n, c in m.cameras.items()}
    c = reference_cameras[sorted(reference_cameras)[0]]
    return Camera(c.fx, c.fy, c.cx, c.cy, c.width, c.height)
