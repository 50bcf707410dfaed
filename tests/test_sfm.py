"""SfM with pycolmap (METHOD.md §1): the 12 real lund_door photos register and their
camera centres agree with the ground-truth model after a similarity alignment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from oscd_core.camera import read_colmap_model, similarity_align
from oscd_core.errors import InputError, ReconstructionError
from oscd_core.recon.sfm import SfMConfig, run_sfm

SHARED = Path(__file__).resolve().parents[2] / "shared"
LUND = SHARED / "data" / "real" / "lund_door"


def _downscaled_copy(src: Path, dst: Path, max_side: int = 800) -> Path:
    import cv2

    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.iterdir()):
        im = cv2.imread(str(p))
        if im is None:
            continue
        h, w = im.shape[:2]
        s = max_side / max(h, w)
        cv2.imwrite(str(dst / p.name), cv2.resize(im, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA))
    return dst


def test_empty_or_missing_folder_is_a_clear_error(tmp_path):
    with pytest.raises(InputError):
        run_sfm(tmp_path / "nope", tmp_path / "work")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReconstructionError, match="no images"):
        run_sfm(tmp_path / "empty", tmp_path / "work")


def test_unrelated_images_fail_with_reconstruction_error(tmp_path):
    import cv2

    d = tmp_path / "noise"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):   # independent white noise: nothing matches, nothing registers
        cv2.imwrite(str(d / f"{i}.png"), (rng.random((120, 160)) * 255).astype(np.uint8))
    with pytest.raises(ReconstructionError):
        run_sfm(d, tmp_path / "work", SfMConfig(max_num_features=1024))


@pytest.mark.slow
def test_sfm_lund_door_registers_and_matches_ground_truth(tmp_path):
    if not (LUND / "images").is_dir():
        pytest.skip(f"real data not found at {LUND} (the shared/ folder beside the repository)")
    images = _downscaled_copy(LUND / "images", tmp_path / "images")
    model = run_sfm(images, tmp_path / "work", SfMConfig(max_num_features=4096))
    assert len(model.cameras) >= 11
    assert not model.distorted and model.images_dir is not None and model.images_dir.is_dir()
    assert all((model.images_dir / n).is_file() for n in model.cameras)
    cam = next(iter(model.cameras.values()))
    w, h = cam.width, cam.height
    assert abs(w - 536) <= 4 and abs(h - 800) <= 4    # the downscaled photos (pinhole after undistortion)

    gt = read_colmap_model(LUND / "colmap_ground_truth")
    names = sorted(set(model.cameras) & set(gt.cameras))
    src = np.stack([model.cameras[n].center for n in names])
    dst = np.stack([gt.cameras[n].center for n in names])
    s, R, t = similarity_align(src, dst)
    err = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
    extent = 1.1 * np.linalg.norm(dst - dst.mean(0), axis=1).max()
    rel = float(np.median(err) / extent)
    print(f"lund_door SfM: {len(model.cameras)}/12 registered, median centre error {rel:.2e} of the scene extent")
    assert rel < 0.01
