"""Input checks run before a flow starts: an image folder exists, every image decodes,
all have one size (and the site's camera size); one InputError saying what to do."""

from __future__ import annotations

from pathlib import Path

from oscd_core.errors import InputError
from oscd_core.io import IMAGE_SUFFIXES, image_size, list_images


def check_image_folder(folder: str | Path, what: str = "images", expected_size: tuple[int, int] | None = None,
                       min_images: int = 1, allow_empty: bool = False) -> list[Path]:
    """The images of `folder`, after checking each decodes and all have one size.

    expected_size (width, height): the site's camera size. InputError with what to do
    for a missing folder, an empty folder, a corrupt image or a size mismatch."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"{what} folder not found: {folder}")
    if not folder.is_dir():
        raise InputError(f"{what} path is not a folder: {folder}")
    paths = list_images(folder)
    if not paths and allow_empty:
        return []
    if len(paths) < min_images:
        have = "no images" if not paths else f"only {len(paths)} image(s)"
        raise InputError(f"{what} folder {folder} holds {have} ({'/'.join(s[1:] for s in IMAGE_SUFFIXES)}); "
                         f"need at least {min_images}")
    first = None
    for p in paths:
        size = image_size(p)
        if expected_size is not None and tuple(size) != tuple(expected_size):
            raise InputError(f"image {p} is {size[0]}x{size[1]} but this site's camera is "
                             f"{expected_size[0]}x{expected_size[1]}; resize the images or create a new site")
        if first is None:
            first = size
        elif size != first:
            raise InputError(f"image {p} is {size[0]}x{size[1]} but {paths[0].name} is {first[0]}x{first[1]}; "
                             "all images of a capture must have one size")
    return paths
