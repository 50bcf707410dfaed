"""The reference stage end to end (oscd_core.recon.reference): a tiny synthetic scene with
its COLMAP model → pinhole cameras → trained 3DGS → pose index, cached on disk in the
layout the benchmarks keep (reference.ply, pose_index.npz, reference.json)."""

import json

import pytest

from oscd_core.errors import InputError
from oscd_core.recon.reference import ReferenceScene, build_reference, reference_cameras
from oscd_core.recon.train import TrainConfig


def test_reference_stage_end_to_end_and_cached(tmp_path):
    from oscd_core.synthetic import cached_site

    site = cached_site("tiny", 1)
    images, model = site / "reference_scene" / "images", site / "reference_scene" / "sparse_gt"
    train = TrainConfig.preset("test", iterations=30, max_side=64, holdout_every=0)
    ref, _ = build_reference(images, tmp_path, model, train=train, pose="cpu", progress=False)
    assert isinstance(ref, ReferenceScene) and len(ref.gaussians) > 0
    assert set(ref.cameras) == set(ref.images) and len(ref.cameras) >= 2
    assert all(p.is_file() for p in ref.images.values())
    for name in ("reference.ply", "pose_index.npz", "reference.json"):
        assert (tmp_path / name).is_file()
    info = json.loads((tmp_path / "reference.json").read_text())
    assert info["iterations"] == 30 and info["cameras_from"] == "colmap"
    # a second call reads the cache: the same Gaussians, no training
    again, _ = build_reference(images, tmp_path, model, train=train, pose="cpu", progress=False)
    assert len(again.gaussians) == len(ref.gaussians) and again.info["train_s"] == info["train_s"]


def test_reference_cameras_need_the_models_images(tmp_path):
    from oscd_core.synthetic import cached_site

    site = cached_site("tiny", 1)
    empty = tmp_path / "images"
    empty.mkdir()
    with pytest.raises(InputError, match="describes 0 of the images"):
        reference_cameras(empty, tmp_path, site / "reference_scene" / "sparse_gt")
    with pytest.raises(InputError, match="COLMAP model folder not found"):
        reference_cameras(empty, tmp_path, tmp_path / "nope")
