"""Pinhole cameras, COLMAP text models and similarity alignment."""

from pathlib import Path

import numpy as np
import pytest

from oscd_core.camera import (Camera, quat_to_rotmat, read_colmap_model, rotmat_to_quat, similarity_align,
                              write_colmap_text)
from oscd_core.errors import InputError

SHARED = Path(__file__).resolve().parents[2] / "shared"
LUND = SHARED / "data" / "real" / "lund_door"


def test_look_at_projects_target_to_principal_point():
    cam = Camera.look_at([1, -2, -4], [0.5, 0.2, 1.0], [0, -1, 0], 100, 110, 64, 48, 128, 96)
    uv, z = cam.project(np.array([[0.5, 0.2, 1.0]]))
    assert np.allclose(uv[0], [64, 48]) and z[0] > 0
    assert np.allclose(cam.R @ cam.R.T, np.eye(3)) and np.isclose(np.linalg.det(cam.R), 1)
    assert np.allclose(cam.center, [1, -2, -4])
    assert np.allclose(cam.camera_to_world @ cam.world_to_camera, np.eye(4))


def test_resize_scales_projections():
    cam = Camera.look_at([0, 0, -3], [0, 0, 0], [0, -1, 0], 100, 100, 64, 48, 128, 96)
    pts = np.random.default_rng(0).normal(size=(10, 3)) * 0.5
    small = cam.resized(64, 48)
    assert np.allclose(small.project(pts)[0], cam.project(pts)[0] / 2)
    assert small.to_dict() == Camera.from_dict(small.to_dict()).to_dict()


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        assert np.allclose(rotmat_to_quat(quat_to_rotmat(q)), q, atol=1e-9)


def test_colmap_text_round_trip(tmp_path):
    cams = {f"im{i}.png": Camera.look_at([np.cos(i), 0.1 * i, np.sin(i) - 3], [0, 0, 0], [0, -1, 0],
                                         90 + i, 91 + i, 40, 30, 80, 60) for i in range(5)}
    pts = np.random.default_rng(2).normal(size=(30, 3))
    write_colmap_text(tmp_path / "m", cams, pts)
    model = read_colmap_model(tmp_path / "m")
    assert sorted(model.cameras) == sorted(cams) and not model.distorted
    for n, c in cams.items():
        d = model.cameras[n]
        assert np.allclose(d.R, c.R, atol=1e-9) and np.allclose(d.t, c.t, atol=1e-9)
        assert (d.fx, d.fy, d.width) == (c.fx, c.fy, c.width)
    assert np.allclose(np.sort(model.points, 0), np.sort(pts, 0))


def test_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_colmap_model(tmp_path / "nope")


def test_similarity_align_recovers_transform():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    R = quat_to_rotmat(rng.normal(size=4))
    dst = 2.5 * src @ R.T + np.array([1, -2, 3])
    s, R2, t = similarity_align(src, dst)
    assert np.isclose(s, 2.5) and np.allclose(R2, R) and np.allclose(s * src @ R2.T + t, dst)
    # the rigid fit keeps s = 1: on scaled data it finds the rotation, not the scale
    s1, R3, _ = similarity_align(src, dst, scale=False)
    assert s1 == 1.0 and np.allclose(R3, R)


@pytest.mark.skipif(not LUND.is_dir(), reason=f"shared data not found at {LUND}")
def test_reads_real_colmap_model_with_distortion():
    model = read_colmap_model(LUND / "colmap_ground_truth")
    assert len(model.cameras) == 12 and model.distorted  # SIMPLE_RADIAL
    cam = model.cameras["DSC_0001.JPG"]
    assert (cam.width, cam.height) == (1296, 1936)
    assert len(model.points) > 10_000
