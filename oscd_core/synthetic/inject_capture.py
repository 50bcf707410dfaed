"""A real capture prepared for change injection (issue 12): images + COLMAP cameras at a
working size, split into reference and inference views, and the scene's depth at every
view (a quick reference 3DGS depth render, holes filled from the COLMAP points).

`load_capture(real_dir)` finds, checks, undistorts and scales the capture;
`scene_depths(capture, cache)` returns one z-depth map per view, cached on disk so that
every seed of one capture reuses it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera, undistort_colmap_model
from ..errors import InputError
from ..io import fit_max_side, is_image, list_images, read_colmap_model, read_image, write_folder_atomically

log = logging.getLogger(__name__)

CAPTURE_VERSION = "1"
DEPTH_VERSION = "2"
MODEL_DIRS = ("colmap_ground_truth", "sparse/0", "sparse", "colmap", "model")
MIN_IMAGES = 4


@dataclass
class Capture:
    """The real views at the working size: `images[name]` H×W×3 float32 sRGB in [0, 1],
    `cameras[name]` PINHOLE at that size; `reference` / `inference` are names in order."""

    root: Path
    images: dict[str, np.ndarray]
    cameras: dict[str, Camera]
    points: np.ndarray
    colors: np.ndarray
    reference: list[str]
    inference: list[str]
    source_names: dict[str, str] = field(default_factory=dict)   # working name → file in REAL_DIR
    key: str = ""                                                # content hash: images + model + size
    undistorted: bool = False

    @property
    def names(self) -> list[str]:
        return sorted(self.cameras)


def find_model(root: Path, colmap: Path | None = None) -> Path | None:
    if colmap is not None:
        if not Path(colmap).is_dir():
            raise InputError(f"--colmap {colmap}: no such folder")
        return Path(colmap)
    for rel in MODEL_DIRS:
        d = root / rel
        if d.is_dir() and any((d / f"cameras{ext}").is_file() for ext in (".txt", ".bin")):
            return d
    return None


def find_images(root: Path) -> Path:
    for d in (root / "images", root):
        if d.is_dir() and any(is_image(p) for p in d.iterdir()):
            return d
    raise InputError(f"{root}: no images found (expected {root}/images/*.jpg|png)")


def split_views(names: list[str], n_reference: int | None = None) -> tuple[list[str], list[str]]:
    """Interleaved split of the views sorted by name: with N views and n_inf = N − K inference
    views, view j of the inference set is the one at position floor((j + ½)·N / n_inf); the
    rest are the reference. K defaults to round(2N/3); at least 2 views on each side."""
    n = len(names)
    k = round(2 * n / 3) if n_reference is None else int(n_reference)
    if not 2 <= k <= n - 2:
        raise InputError(f"--n-reference {k}: must leave at least 2 reference and 2 inference views of {n}")
    n_inf = n - k
    pos = sorted({int((j + 0.5) * n / n_inf) for j in range(n_inf)})
    inf = [names[i] for i in pos]
    return [x for x in names if x not in inf], inf


def _hash_files(paths: list[Path], extra: str) -> str:
    h = hashlib.sha256(extra.encode())
    for p in paths:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    base = os.environ.get("OSCD_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "oscd") / "inject"


def load_capture(real_dir: str | Path, max_side: int = 480, n_reference: int | None = None,
                 colmap: str | Path | None = None, cache: str | Path | None = None, sfm: bool = False) -> Capture:
    """Read a real capture: images (REAL_DIR/images or REAL_DIR) and a COLMAP model
    (colmap_ground_truth/, sparse/0, sparse/, colmap/ or model/, or `colmap`). Distorted
    camera models are undistorted to PINHOLE with pycolmap (cached); every view is scaled so
    its longer side is at most `max_side`. Without a model, `sfm=True` runs SfM first."""
    root = Path(real_dir)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder (give a folder with images/ and a COLMAP model)")
    img_dir = find_images(root)
    files = list_images(img_dir)
    if len(files) < MIN_IMAGES:
        raise InputError(f"{img_dir}: {len(files)} image(s); injection needs at least {MIN_IMAGES} views of the scene")
    unreadable = [p.name for p in files if not cv2.haveImageReader(str(p))]
    if unreadable:
        raise InputError(f"{img_dir}: cannot read image {unreadable[0]} (not an image file or corrupt); "
                         "remove or replace it")
    cache = Path(cache) if cache is not None else cache_root()
    model_dir = find_model(root, colmap)
    if model_dir is None and not sfm:
        raise InputError(f"{root}: no COLMAP model (looked for {', '.join(MODEL_DIRS)}); pass --colmap DIR, "
                         "or --sfm to reconstruct the cameras first")
    model_files = sorted(p for p in model_dir.iterdir() if p.is_file()) if model_dir is not None else []
    key = _hash_files(files + model_files, f"v{CAPTURE_VERSION}|{max_side}")
    work = cache / key
    if model_dir is None:
        from ..recon.sfm import SfMConfig, run_sfm

        log.info("no COLMAP model in %s: running SfM into %s", root, work / "sfm")
        model = run_sfm(img_dir, work / "sfm", SfMConfig())
        src_dir = Path(getattr(model, "images_dir", None) or img_dir)
        undistorted = src_dir != img_dir
    else:
        model = read_colmap_model(model_dir, work / "model_clean")
        src_dir, undistorted = img_dir, False
        if model.distorted:
            und = work / "undistorted"
            if not (und / "sparse").is_dir():   # seeds of one capture may be injected side by side
                log.info("undistorting %s to PINHOLE with pycolmap", model_dir)
                write_folder_atomically(und, lambda tmp: undistort_colmap_model(model_dir, img_dir, tmp),
                                        complete=lambda d: (d / "sparse").is_dir())
            model, src_dir = read_colmap_model(und / "sparse"), und / "images"
            undistorted = True
    by_name = {p.name: p for p in files}
    names = [n for n in model.names if n in by_name or (src_dir / n).is_file()]
    missing = [n for n in model.names if n not in names]
    if missing:
        log.warning("%d view(s) of the model have no image file: %s", len(missing), ", ".join(missing[:5]))
    if len(names) < MIN_IMAGES:
        raise InputError(f"{root}: only {len(names)} image(s) match the COLMAP model {model_dir}; "
                         f"need at least {MIN_IMAGES}")
    images, cameras, source = {}, {}, {}
    for n in names:
        path = src_dir / n if (src_dir / n).is_file() else by_name[n]
        img = read_image(path)
        cam = model.cameras[n]
        h, w = img.shape[:2]
        if (w, h) != (cam.width, cam.height):
            raise InputError(f"{path}: image is {w}×{h} but the COLMAP model says {cam.width}×{cam.height}")
        img, cam = fit_max_side(img, cam, max_side)
        stem = Path(n).stem
        if stem in images:
            raise InputError(f"{root}: two images share the name {stem!r}; rename one")
        images[stem], cameras[stem], source[stem] = np.clip(img, 0, 1), cam, n
    ref, inf = split_views(sorted(images), n_reference)
    if len(model.points) == 0:
        raise InputError(f"{model_dir}: the COLMAP model has no 3D points; depth and the reference 3DGS need them")
    return Capture(root, images, cameras, model.points, model.colors, ref, inf, source, key, undistorted)


# ---------------------------------------------------------------------------------------
# depth of the real scene at every view
# ---------------------------------------------------------------------------------------
def point_depth(cam: Camera, points: np.ndarray) -> np.ndarray:
    """Nearest COLMAP point z-depth per pixel (0 where none projects)."""
    uv, z = cam.project(points)
    ok = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    d = np.full(cam.height * cam.width, np.inf)
    idx = uv[ok, 1].astype(int) * cam.width + uv[ok, 0].astype(int)
    np.minimum.at(d, idx, z[ok])
    d = d.reshape(cam.height, cam.width)
    d[~np.isfinite(d)] = 0.0
    return d.astype(np.float32)


def fuse_depth(gs_depth: np.ndarray, gs_alpha: np.ndarray, pts: np.ndarray, min_alpha: float = 0.5
               ) -> tuple[np.ndarray, dict]:
    """The 3DGS depth where its opacity is ≥ min_alpha; elsewhere the COLMAP points (dilated
    nearest-point depth), then the nearest valid depth. Returns the map and agreement figures."""
    from scipy import ndimage

    d = np.where(gs_alpha >= min_alpha, gs_depth, 0.0).astype(np.float32)
    both = (d > 0) & (pts > 0)
    rel = np.abs(d[both] - pts[both]) / pts[both] if both.any() else np.zeros(0)
    # a point far behind the 3DGS surface is hidden from this view: only points in front of or
    # on the surface count as evidence (their depth agrees within 5 %)
    hole = d <= 0
    if hole.any() and (pts > 0).any():
        dil = ndimage.grey_dilation(np.where(pts > 0, -pts, -np.inf), size=3)
        dil = np.where(np.isfinite(dil), -dil, 0.0)
        d = np.where(hole & (dil > 0), dil, d)
    if (d <= 0).any() and (d > 0).any():
        _, (ii, jj) = ndimage.distance_transform_edt(d <= 0, return_indices=True)
        d = d[ii, jj]
    stats = {"gs_coverage": float((gs_alpha >= min_alpha).mean()),
             "points_agree_5pct": float((rel < 0.05).mean()) if rel.size else None,
             "points_median_rel_err": float(np.median(rel)) if rel.size else None}
    return d.astype(np.float32), stats


def depth_train_config(iterations: int, side: int):
    from ..recon.train import TrainConfig

    return TrainConfig.preset("cpu", iterations=iterations, max_side=side, holdout_every=0,
                              densify_from=min(100, iterations // 4), densify_until=iterations * 3 // 4,
                              densify_every=50, max_gaussians=30_000)


def scene_depths(capture: Capture, cache: str | Path | None = None, iterations: int = 300, train_side: int = 160
                 ) -> tuple[dict[str, np.ndarray], dict]:
    """z-depth (float32, scene units) of the real scene at every view of `capture`: a quick
    3DGS trained on the reference views (`iterations` at `train_side` px), rendered at each
    view, fused with the COLMAP points (`fuse_depth`). Cached under cache/<key>/depth_*."""
    import torch

    from ..recon.train import train_reference
    from ..render import rasterize

    cache = Path(cache) if cache is not None else cache_root()
    tag = f"depth_v{DEPTH_VERSION}_{iterations}_{train_side}_" + hashlib.sha256("|".join(capture.reference).encode()).hexdigest()[:8]
    folder = cache / capture.key / tag

    def cached(d: Path) -> dict | None:
        """The info of a whole depth folder for these views, else None."""
        info = json.loads((d / "info.json").read_text()) if (d / "info.json").is_file() else {}
        return info if sorted(info.get("views", [])) == capture.names else None

    info = cached(folder)
    if info is not None:
        return {n: np.load(folder / f"{n}.npy") for n in capture.names}, info

    def build(tmp: Path) -> tuple[dict[str, np.ndarray], dict]:
        ref = capture.reference
        res = train_reference([capture.images[n] for n in ref], [capture.cameras[n] for n in ref],
                              capture.points, capture.colors, depth_train_config(iterations, train_side))
        g = res.gaussians
        g.save_ply(tmp / "depth_gaussians.ply")
        depths, stats = {}, {}
        with torch.no_grad():
            for n in capture.names:
                # rendered at the training resolution (rendered larger, the small splats leave
                # gaps of low opacity), then upsampled to the working size
                cam = capture.cameras[n]
                small = cam.scaled(min(1.0, train_side / max(cam.width, cam.height)))
                out = rasterize(g, small, backend="numba")
                alpha = out.alpha.cpu().numpy()
                dep = (out.depth / out.alpha.clamp(min=1e-6)).cpu().numpy()
                size = (cam.width, cam.height)
                alpha = cv2.resize(alpha, size, interpolation=cv2.INTER_LINEAR)
                dep = cv2.resize(dep, size, interpolation=cv2.INTER_NEAREST)
                depths[n], stats[n] = fuse_depth(dep, alpha, point_depth(cam, capture.points))
                np.save(tmp / f"{n}.npy", depths[n])
        info = {"views": capture.names, "iterations": iterations, "train_side": train_side,
                "psnr_train": res.psnr_train, "n_gaussians": len(g), "per_view": stats}
        (tmp / "info.json").write_text(json.dumps(info, indent=1))
        return depths, info

    # the seeds of one capture may be injected side by side: the first whole folder stays
    return write_folder_atomically(folder, build, complete=lambda d: cached(d) is not None)
