"""One I/O policy (oscd_core.io): image listing, reading without EXIF orientation (as
pycolmap/COLMAP), GT masks, COLMAP models with numpy-2 reprs, folders written atomically."""
import shutil

import numpy as np
import pytest
from PIL import Image

from oscd_core.errors import InputError
from oscd_core.io import (IMAGE_SUFFIXES, image_size, is_image, list_images, load_gt_masks, read_image,
                          read_mask, write_folder_atomically)


def test_exif_orientation_is_not_applied(tmp_path):
    """A phone photo stored 64×32 with EXIF orientation 6 ("rotate 90° to view") is read
    as stored, 64 wide: that is what COLMAP calibrated."""
    rgb = np.zeros((32, 64, 3), np.uint8)
    rgb[:, :32] = (255, 0, 0)
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "phone.jpg"
    Image.fromarray(rgb).save(path, exif=exif.tobytes(), quality=95)
    with Image.open(path) as im:
        assert im.getexif()[0x0112] == 6
    img = read_image(path)
    assert img.shape == (32, 64, 3) and img.dtype == np.float32
    assert img[16, 8, 0] > 0.9 and img[16, 56, 0] < 0.1      # red on the left, as stored
    assert image_size(path) == (64, 32)


def test_listing_masks_and_errors(tmp_path):
    m = np.zeros((6, 8), np.uint8)
    m[:3] = 255
    Image.fromarray(m).save(tmp_path / "b.png")
    Image.fromarray(m).save(tmp_path / "a.PNG")
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / ".hidden.png").write_bytes(b"")
    assert [p.name for p in list_images(tmp_path)] == ["a.PNG", "b.png"]
    assert ".png" in IMAGE_SUFFIXES and not is_image(tmp_path / "notes.txt")
    masks = load_gt_masks(tmp_path)
    assert sorted(masks) == ["a", "b"] and masks["a"].dtype == bool and masks["a"].sum() == 24
    with pytest.raises(InputError, match="frames are 4x4"):
        read_mask(tmp_path / "b.png", (4, 4))
    with pytest.raises(InputError, match="cannot read image"):
        read_image(tmp_path / "notes.txt")
    with pytest.raises(InputError, match="no such file"):
        read_image(tmp_path / "missing.png")


def test_write_folder_atomically(tmp_path):
    """A failed build leaves neither the folder nor its temporary sibling; a build writes the whole
    folder or none of it; an incomplete folder is replaced; one that another writer completed while
    this build ran is kept, and this build's folder dropped."""
    dest = tmp_path / "entry"

    def fail(tmp):
        (tmp / "part").write_text("half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        write_folder_atomically(dest, fail)
    assert list(tmp_path.iterdir()) == []

    def build(text):
        def write(tmp):
            (tmp / "done").write_text(text)
            return text
        return write

    dest.mkdir()
    (dest / "part").write_text("half")       # an older writer's leftovers: not complete
    done = lambda d: (d / "done").is_file()   # noqa: E731
    assert write_folder_atomically(dest, build("first"), complete=done) == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["entry"]
    assert [p.name for p in dest.iterdir()] == ["done"] and (dest / "done").read_text() == "first"

    def racing(tmp):     # another process finishes `dest` while this build runs
        shutil.rmtree(dest)
        dest.mkdir()
        (dest / "done").write_text("theirs")
        (tmp / "done").write_text("ours")
        return "ours"

    assert write_folder_atomically(dest, racing, complete=done) == "ours"
    assert (dest / "done").read_text() == "theirs"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["entry"]
    # without `complete`, the folder is always replaced
    assert write_folder_atomically(dest, racing) == "ours"
    assert (dest / "done").read_text() == "ours"
