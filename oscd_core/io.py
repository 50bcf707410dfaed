"""Reading the project's inputs from disk: image folders, images, GT masks, COLMAP models
(ARCHITECTURE.md, "Data on disk"), and bringing an image with its camera to a working
size. Every stage reads through here, so there is one policy. Also the one way to write a
folder that others may read meanwhile (a generated site, a cache entry): `write_folder_atomically`.

EXIF policy: the orientation tag is NOT applied. pycolmap/COLMAP read the stored pixels
as they are, so a photo rotated by its EXIF tag would otherwise mismatch its camera.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Callable, TypeVar

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from .camera import Camera, ColmapModel, read_colmap_model as _read_colmap_model
from .errors import InputError

log = logging.getLogger(__name__)
T = TypeVar("T")

#: suffixes (lower case) of the files taken as images
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_NP_REPR = re.compile(r"np\.(?:float|int)\d*\(([^()]*)\)")


def to_uint8(x: np.ndarray) -> np.ndarray:
    """Floats in [0, 1] (clipped) → uint8 by rounding to the nearest level: the one quantisation the
    project stores images and colours with."""
    return np.clip(np.rint(np.asarray(x) * 255.0), 0, 255).astype(np.uint8)


def is_image(path: str | Path) -> bool:
    """An image file by its suffix (hidden files are not images)."""
    p = Path(path)
    return p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")


def list_images(folder: str | Path) -> list[Path]:
    """The image files of a folder, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if is_image(p))


def _decode(path: Path, mode: str) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()  # decodes fully: a truncated file raises here
            return np.asarray(im.convert(mode))  # no ImageOps.exif_transpose: stored pixels, as COLMAP
    except FileNotFoundError:
        raise InputError(f"cannot read image {path}: no such file") from None
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as exc:
        raise InputError(f"cannot read image {path}: {exc}; replace or remove the file") from None


def read_image(path: str | Path) -> np.ndarray:
    """H×W×3 float32 RGB in [0, 1], EXIF orientation not applied; InputError for a
    missing, unreadable, corrupt or truncated file."""
    return _decode(Path(path), "RGB").astype(np.float32) / 255.0


def fit_max_side(image: np.ndarray, camera: Camera, max_side: int) -> tuple[np.ndarray, Camera]:
    """The image and its camera downscaled (area filter) so that the longer side is at most
    `max_side` (0: no limit); unchanged when already small enough. The camera must describe
    the image's size: InputError otherwise."""
    h, w = image.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise InputError(f"image of {w}×{h} does not match its camera ({camera.width}×{camera.height})")
    if max_side and max(w, h) > max_side:
        s = max_side / max(w, h)
        nw, nh = max(1, round(w * s)), max(1, round(h * s))
        image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        camera = camera.resized(nw, nh)
    return image, camera


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image, after checking the whole file decodes."""
    im = _decode(Path(path), "RGB")
    return im.shape[1], im.shape[0]


def read_mask(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A binary mask image (grey level > 127 = changed) as H×W bool; InputError when
    `shape` (H, W) is given and differs."""
    m = _decode(Path(path), "L") > 127
    if shape is not None and m.shape != tuple(shape):
        raise InputError(f"ground-truth mask {path} is {m.shape[1]}x{m.shape[0]}, frames are "
                         f"{shape[1]}x{shape[0]}; give masks of the frames' size")
    return m


def load_gt_masks(folder: str | Path) -> dict[str, np.ndarray]:
    """GT masks of a folder by image stem (unreadable files are logged and skipped)."""
    out = {}
    for p in list_images(folder):
        try:
            out[p.stem] = read_mask(p)
        except InputError as exc:
            log.warning("%s: skipped", exc)
    return out


def read_colmap_model(path: str | Path, scratch: str | Path | None = None) -> ColmapModel:
    """A COLMAP model folder (.bin or .txt), tolerating text models whose numbers were
    written as `np.float64(x)` (numpy ≥ 2 repr): those are cleaned into `scratch`
    (default: a hidden folder beside the model) and read from there."""
    path = Path(path)
    try:
        return _read_colmap_model(path)
    except InputError:
        txt = path / "images.txt"
        if not txt.is_file() or "np." not in txt.read_text()[:4000]:
            raise
    dst = Path(scratch) if scratch is not None else path.parent / f".{path.name}.clean"
    dst.mkdir(parents=True, exist_ok=True)
    for f in path.iterdir():
        if f.suffix == ".txt":
            (dst / f.name).write_text(_NP_REPR.sub(r"\1", f.read_text()))
    log.warning("%s: numbers written as np.float64(...); read a cleaned copy in %s", path, dst)
    model = _read_colmap_model(dst)
    model.path = path
    return model


def write_folder_atomically(dest: str | Path, build: Callable[[Path], T],
                            complete: Callable[[Path], bool] | None = None) -> T:
    """`build(folder)` into a temporary sibling of `dest`, then moved to `dest` in one rename: a
    failure or a kill never leaves a half-written `dest`, and a reader never sees one. An existing
    `dest` is replaced, unless `complete(dest)` says it is whole: then another process finished the
    same folder first, and it is kept (this build is dropped). Returns what `build` returned."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        result = build(tmp)
        if complete is None or not (dest.exists() and complete(dest)):
            if dest.exists():   # an incomplete leftover (or, without `complete`, any earlier folder)
                shutil.rmtree(dest, ignore_errors=True)   # a concurrent writer may remove it too
            try:
                os.replace(tmp, dest)
            except OSError:   # another writer's folder came between our check and the rename
                if complete is None or not complete(dest):
                    raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)   # gone after the rename; dropped otherwise
    return result
