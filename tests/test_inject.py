"""Changes injected into a real capture (issue 12) on a small crop of lund_door: masks agree
with the manifest and with the pixels that changed, occlusion by the real scene, the PASLCD
layout the detector reads, determinism, the no-change site, and one clear error per bad
input folder."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from oscd_core.errors import InputError
from oscd_core.synthetic import InjectConfig, inject_site
from oscd_core.synthetic.inject import _texture_bank
from oscd_core.synthetic.inject_capture import load_capture, scene_depths, split_views
from oscd_core.synthetic.inject_geometry import frame_from_normal, object_state, render_object
from oscd_core.synthetic.raycast import DeviceTextures
from oscd_core.synthetic.scene import make_object

_REPO = Path(__file__).resolve().parents[1]
# the project's shared data beside the checkout (as in test_camera), in it, or the workplace's
LUND = next((p / "data" / "real" / "lund_door" for p in (_REPO.parent / "shared", _REPO / "shared",
                                                         Path("/work/shared")) if (p / "data" / "real" / "lund_door").is_dir()),
            _REPO.parent / "shared" / "data" / "real" / "lund_door")
KEEP = [f"DSC_{i:04d}.JPG" for i in range(3, 9)]
CFG = InjectConfig(max_side=120, n_reference=3, n_changes=3, depth_iterations=120, depth_train_side=96,
                   min_pixels=20)

pytestmark = pytest.mark.skipif(not LUND.is_dir(), reason="lund_door data not found")


def make_crop(folder: Path, keep=KEEP, size=(162, 242)) -> Path:
    """6 lund_door photos at 1/8 size with their (distorted, SIMPLE_RADIAL) model rescaled."""
    import pycolmap

    (folder / "images").mkdir(parents=True)
    rec = pycolmap.Reconstruction(str(LUND / "colmap_ground_truth"))
    for im in list(rec.images.values()):
        if im.name not in keep:
            rec.deregister_frame(im.frame_id)
    for cam in rec.cameras.values():
        cam.rescale(*size)
    (folder / "sparse" / "0").mkdir(parents=True)
    rec.write_text(str(folder / "sparse" / "0"))
    for name in keep:
        im = cv2.imread(str(LUND / "images" / name))
        cv2.imwrite(str(folder / "images" / name), cv2.resize(im, size, interpolation=cv2.INTER_AREA))
    return folder


@pytest.fixture(scope="module")
def crop(tmp_path_factory) -> Path:
    return make_crop(tmp_path_factory.mktemp("lund_crop"))


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("inject_cache")


@pytest.fixture(scope="module")
def site(crop, cache, tmp_path_factory) -> Path:
    return inject_site(crop, 0, tmp_path_factory.mktemp("sites") / "s0", CFG, preview=True, cache=cache)


def _masks(site: Path) -> dict[str, np.ndarray]:
    return {p.name: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted((site / "gt_mask").glob("*.png"))}


def test_split_is_interleaved():
    names = [f"v{i:02d}" for i in range(12)]
    ref, inf = split_views(names)
    assert inf == ["v01", "v04", "v07", "v10"] and len(ref) == 8
    assert split_views(names, 9)[1] == ["v02", "v06", "v10"]
    with pytest.raises(InputError, match="n-reference"):
        split_views(names, 11)


def test_layout_masks_and_manifest(site, crop):
    from oscd_core.change import SceneLayout
    from oscd_core.io import read_colmap_model

    m = json.loads((site / "manifest.json").read_text())
    kinds = [c["kind"] for c in m["changes"]]
    assert kinds == ["added", "removed", "repainted"]
    layout = SceneLayout.from_dir(site, use_gt_poses=True)        # what `oscd detect` reads
    ref_model, inf_model = read_colmap_model(layout.reference_model), read_colmap_model(layout.inference_model)
    W, H = m["image_size"]
    assert max(W, H) == CFG.max_side and not ref_model.distorted
    assert sorted(ref_model.cameras) == m["reference"]["views"] and sorted(inf_model.cameras) == m["rounds"][0]["views"]
    masks = _masks(site)
    assert sorted(masks) == m["rounds"][0]["views"]
    for view, mask in masks.items():
        assert mask.shape == (H, W) and set(np.unique(mask)) <= {0, 255}
        seen = {c["id"]: c["visible_in"].get(view, 0) for c in m["changes"]}
        assert mask.any() == any(v > 0 for v in seen.values()), view
        assert (mask > 0).sum() >= max(seen.values())
        assert (mask > 0).sum() <= sum(seen.values())
    for c in m["changes"]:
        assert c["n_views"] >= CFG.min_views
        assert sum(px >= CFG.min_pixels for px in c["visible_in"].values()) == c["n_views"]
    removed = next(c for c in m["changes"] if c["kind"] == "removed")
    assert sum(px >= CFG.min_pixels for px in removed["reference_visible_in"].values()) >= CFG.min_reference_views
    assert (site / "preview.png").is_file()


def test_masks_are_where_the_images_changed(site, crop, cache):
    """Inference pixels of added objects and repainted patches differ from the real photo (a
    removed object's GT pixels show the real scene, unchanged); reference images differ where
    the removed object was composited."""
    cap = load_capture(crop, CFG.max_side, CFG.n_reference, cache=cache)
    m = json.loads((site / "manifest.json").read_text())
    for view, mask in _masks(site).items():
        img = cv2.cvtColor(cv2.imread(str(site / "inference_scene" / "images" / view)), cv2.COLOR_BGR2RGB)
        src = np.round(cap.images[view[:-4]] * 255).astype(int)
        diff = np.abs(img.astype(int) - src).max(-1) > 2
        shown = sum(c["visible_in"].get(view, 0) for c in m["changes"] if c["kind"] != "removed")
        assert diff[mask > 0].sum() >= 0.8 * shown
    removed = next(c for c in m["changes"] if c["kind"] == "removed")
    for view in m["reference"]["views"]:
        img = cv2.cvtColor(cv2.imread(str(site / "reference_scene" / "images" / view)), cv2.COLOR_BGR2RGB)
        diff = np.abs(img.astype(int) - np.round(cap.images[view[:-4]] * 255).astype(int)).max(-1) > 2
        assert diff.sum() >= 0.8 * removed["reference_visible_in"].get(view, 0)


def test_object_behind_a_real_surface_is_occluded(crop, cache):
    """An object on the real surface; a foreground surface (the depth map lowered to 60 % on
    a band of columns) hides it there: the mask has exactly that band cut out."""
    cap = load_capture(crop, CFG.max_side, CFG.n_reference, cache=cache)
    depths, _ = scene_depths(cap, cache, CFG.depth_iterations, CFG.depth_train_side)
    view = cap.inference[1]
    cam, depth = cap.cameras[view], depths[view]
    H, W = depth.shape
    r, c = H // 2, W // 2
    p = cam.center + (np.linalg.inv(cam.R) @ np.array([(c + 0.5 - cam.cx) / cam.fx, (r + 0.5 - cam.cy) / cam.fy, 1.0])
                      ) * depth[r, c]
    n = cam.center - p
    obj = make_object("crate", 1, (0.0, 0.0), 0.3, np.random.default_rng(0), (0,))
    tex = DeviceTextures(_texture_bank(np.random.default_rng(0)))
    state = object_state(obj, np.array([0.3, 0.2, 1.0]), 2.5 * obj.footprint, len(tex.sizes) - 1)
    frame = frame_from_normal(p, n / np.linalg.norm(n), -cam.R[1], 0.1 * depth[r, c] / 0.8)
    far = np.full_like(depth, depth.max() * 10)
    free = render_object(frame, state, 1, cam, far, tex, 0.03)
    cols = np.nonzero(free.mask.any(0))[0]
    assert free.pixels > 100 and len(cols) > 8
    band = slice(int(cols[len(cols) // 3]), int(cols[2 * len(cols) // 3]))
    front = far.copy()
    front[:, band] = free.depth[free.depth > 0].min() * 0.6
    hidden = render_object(frame, state, 1, cam, front, tex, 0.03)
    assert not hidden.mask[:, band].any()
    assert hidden.pixels > 0
    inner = np.ones(W, bool)
    inner[band.start - 2:band.stop + 2] = False
    assert (hidden.mask[:, inner] == free.mask[:, inner]).all()


def test_deterministic(site, crop, cache, tmp_path):
    again = inject_site(crop, 0, tmp_path / "again", CFG, preview=True, cache=cache)
    files = sorted(p.relative_to(site) for p in site.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (site / f).read_bytes() == (again / f).read_bytes(), f


def test_no_change_site(crop, cache, tmp_path):
    cap = load_capture(crop, CFG.max_side, CFG.n_reference, cache=cache)
    out = inject_site(crop, 5, tmp_path / "none", CFG.model_copy(update={"n_changes": 0}), cache=cache)
    m = json.loads((out / "manifest.json").read_text())
    assert m["changes"] == []
    masks = _masks(out)
    assert len(masks) == len(cap.inference) and all(not mk.any() for mk in masks.values())
    for view in masks:
        img = cv2.cvtColor(cv2.imread(str(out / "inference_scene" / "images" / view)), cv2.COLOR_BGR2RGB)
        assert np.abs(img.astype(int) - np.round(cap.images[view[:-4]] * 255).astype(int)).max() <= 1


def _bad(folder: Path, what: str, crop: Path) -> Path:
    shutil.copytree(crop, folder)
    if what == "no_model":
        shutil.rmtree(folder / "sparse")
    elif what == "few_images":
        for name in KEEP[3:]:
            (folder / "images" / name).unlink()
    elif what == "unreadable":
        (folder / "images" / KEEP[0]).write_bytes(b"not a jpeg")
    return folder


@pytest.mark.parametrize("what,message", [("no_model", "no COLMAP model"), ("few_images", "at least 4"),
                                          ("unreadable", "cannot read image")])
def test_bad_input_is_one_clear_error(crop, tmp_path, what, message, capsys):
    bad = _bad(tmp_path / what, what, crop)
    with pytest.raises(InputError, match=message):
        inject_site(bad, 0, tmp_path / "out", CFG, cache=tmp_path / "cache")
    assert not (tmp_path / "out").exists()
    from flows.cli import main

    argv, sys.argv = sys.argv, ["oscd", "synth", "--inject", str(bad), "--out", str(tmp_path / "o2"),
                                "--max-side", "120", "--cache", str(tmp_path / "cache")]
    try:
        with pytest.raises(SystemExit) as exc:
            main()
    finally:
        sys.argv = argv
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0]


def test_a_killed_undistortion_or_depth_leaves_no_cache_entry(crop, tmp_path, monkeypatch):
    """The capture's cache entries (undistorted model, depth) are written whole or not at all: a
    run killed half-way leaves nothing that the next run, or a seed injected beside it, would read
    as done; the next run builds them and gets what an uninterrupted run gets."""
    import oscd_core.synthetic.inject_capture as ic

    real_undistort, real_fuse = ic.undistort_colmap_model, ic.fuse_depth

    def undistort_then_die(model_dir, image_dir, out_dir):
        (Path(out_dir) / "sparse").mkdir(parents=True)    # what pycolmap has written when the kill comes
        raise KeyboardInterrupt

    cache = tmp_path / "cache"
    monkeypatch.setattr(ic, "undistort_colmap_model", undistort_then_die)
    with pytest.raises(KeyboardInterrupt):
        load_capture(crop, CFG.max_side, CFG.n_reference, cache=cache)
    monkeypatch.setattr(ic, "undistort_colmap_model", real_undistort)
    assert not [q for q in cache.rglob("*") if q.is_dir() and "undistorted" in q.name]
    cap = load_capture(crop, CFG.max_side, CFG.n_reference, cache=cache)
    assert cap.undistorted

    calls = []

    def fuse_then_die(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_fuse(*args, **kwargs)

    monkeypatch.setattr(ic, "fuse_depth", fuse_then_die)
    with pytest.raises(KeyboardInterrupt):
        scene_depths(cap, cache, CFG.depth_iterations, CFG.depth_train_side)
    monkeypatch.setattr(ic, "fuse_depth", real_fuse)
    assert not [q for q in (cache / cap.key).iterdir() if "depth" in q.name]
    depths, info = scene_depths(cap, cache, CFG.depth_iterations, CFG.depth_train_side)
    again, _ = scene_depths(cap, cache, CFG.depth_iterations, CFG.depth_train_side)   # read from the cache
    assert sorted(depths) == sorted(again) == cap.names and info["views"] == cap.names
    assert all(np.array_equal(depths[n], again[n]) for n in cap.names)
