"""Tests of the synthetic inspection-site generator (issue 3)."""

from __future__ import annotations

import filecmp
import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from oscd_core.camera import read_colmap_model
from oscd_core.errors import InputError
from oscd_core.synthetic import generate_site, get_preset, load_manifest, round_dirs
from oscd_core.synthetic.raycast import DeviceTextures, change_mask, id_depth, render_linear
from oscd_core.synthetic.scene import build_site, changed_object_ids
from oscd_core.synthetic.trajectory import reference_cameras


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """The ray caster's many mid-sized ops run far better on one thread (and the generator
    itself parallelises over views); two intra-op threads on a busy 2-core box spin."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def tiny_campaign(tmp_path_factory) -> Path:
    return generate_site("tiny", 7, tmp_path_factory.mktemp("syn") / "site", rounds=2)


# ---------------------------------------------------------------------------------------
# determinism and layout
# ---------------------------------------------------------------------------------------
def test_same_seed_gives_identical_files(tiny_campaign, tmp_path):
    again = generate_site("tiny", 7, tmp_path / "again", rounds=2)
    a, b = _files(tiny_campaign), _files(again)
    assert a == b and len(a) > 50
    _, mismatch, errors = filecmp.cmpfiles(tiny_campaign, again, a, shallow=False)
    assert not mismatch and not errors


def test_resurvey_adds_the_survey_of_the_state_before_each_round(tiny_campaign, tmp_path):
    """`resurvey` adds round_002/reference_scene/ (the survey's cameras on the state round 1 left)
    and changes no other file; its depth moves only where round 1's changes stand."""
    site = generate_site("tiny", 7, tmp_path / "re", rounds=2, resurvey=True)
    base = [f for f in _files(tiny_campaign) if f != "manifest.json"]
    extra = sorted(set(_files(site)) - set(base) - {"manifest.json"})
    _, mismatch, errors = filecmp.cmpfiles(tiny_campaign, site, base, shallow=False)
    assert not mismatch and not errors
    assert extra and all(f.startswith("round_002/reference_scene/") for f in extra)
    m = load_manifest(site)
    assert "reference_dir" not in m["rounds"][0] and m["rounds"][1]["reference_dir"] == "round_002/reference_scene"
    old, new = tiny_campaign / "reference_scene", site / "round_002/reference_scene"
    for f in ("cameras.txt", "images.txt"):
        assert (old / "sparse_gt" / f).read_bytes() == (new / "sparse_gt" / f).read_bytes()
    moved = []
    for name in m["reference"]["views"]:
        d0, d1 = (np.load(r / "depth" / name.replace(".png", ".npy")) for r in (old, new))
        moved.append(float(np.mean(np.abs(d0 - d1) > 1e-4)))
    assert max(moved) > 0.005 and max(moved) < 0.4          # round 1's objects, not the whole site
    assert sum(v > 0 for v in moved) >= 2


def test_other_seed_gives_other_site():
    cfg = get_preset("tiny")
    a, _ = build_site(cfg, np.random.default_rng([7, 0]))
    b, _ = build_site(cfg, np.random.default_rng([8, 0]))
    pos = lambda s: sorted(o.position for o in s.movable)  # noqa: E731
    assert pos(a) != pos(b)


def test_campaign_layout(tiny_campaign):
    m = load_manifest(tiny_campaign)
    cfg = get_preset("tiny")
    W, H = m["image_size"]
    assert (W, H) == (cfg.capture.width, cfg.capture.height) and W <= 160 and H <= 120
    assert not (tiny_campaign / "inference_scene").exists()          # campaigns: one folder per round
    assert [p.name for p in round_dirs(tiny_campaign)] == ["round_001", "round_002"]
    ref = sorted(p.name for p in (tiny_campaign / "reference_scene/images").glob("*.png"))
    assert len(ref) == cfg.capture.n_reference == len(m["reference"]["views"])
    for r, rdir in zip(m["rounds"], round_dirs(tiny_campaign)):
        imgs = sorted(p.name for p in (rdir / "inference_scene/images").glob("*.png"))
        masks = sorted(p.name for p in (rdir / "gt_mask").glob("*.png"))
        assert imgs == masks == r["views"] and len(imgs) == cfg.capture.n_inference
        union = np.zeros((H, W), bool)
        for name in masks:
            mk = cv2.imread(str(rdir / "gt_mask" / name), cv2.IMREAD_UNCHANGED)
            assert mk.shape == (H, W) and mk.dtype == np.uint8 and set(np.unique(mk)) <= {0, 255}
            union |= mk > 0
            d = np.load(rdir / "inference_scene/depth" / name.replace(".png", ".npy"))
            assert d.dtype == np.float32 and d.shape == (H, W) and (d > 0).all()   # indoor: no sky
        assert union.any()
        lo, hi = cfg.changes.n_changes
        assert lo <= len(r["changes"]) <= hi
        for c in r["changes"]:
            assert c["round"] == r["round"] and c["kind"] in ("added", "removed", "moved", "surface")
            assert c["n_views"] >= cfg.changes.min_views - 1
            assert (c["box_before"] is None) == (c["kind"] == "added")
            assert (c["box_after"] is None) == (c["kind"] == "removed")
        assert {d["kind"] for d in r["distractors"]} >= {"exposure", "white_balance", "gamma", "light_moved",
                                                          "sensor_noise"}
    kinds = {c["kind"] for c in m["changes"]}
    assert kinds == {"added", "removed", "moved", "surface"}
    json.dumps(m)  # plain JSON, no numpy leftovers


def test_round_two_starts_from_round_one(tiny_campaign):
    m = load_manifest(tiny_campaign)
    after1 = {o["id"] for o in m["rounds"][0]["objects"]}
    for c in m["rounds"][1]["changes"]:
        if c["kind"] == "added":
            assert c["object_id"] not in after1 and c["object_id"] > max(after1)   # ids are never reused
        else:
            assert c["object_id"] in after1


def test_gt_poses_and_depth_agree(tiny_campaign):
    """Points of sparse_gt project to pixels whose GT depth equals their camera depth."""
    model = read_colmap_model(tiny_campaign / "reference_scene/sparse_gt")
    assert len(model.cameras) == get_preset("tiny").capture.n_reference and len(model.points) > 1000
    cam = model.cameras["ref_0003.png"]
    depth = np.load(tiny_campaign / "reference_scene/depth/ref_0003.npy")
    uv, z = cam.project(model.points)
    ok = (z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] < cam.height)
    c, r = np.floor(uv[ok]).astype(int).T
    rel = np.abs(depth[r, c] - z[ok]) / z[ok]
    assert ok.sum() > 200
    assert np.mean(rel < 0.02) > 0.6           # the rest are occluded or on depth edges


def test_refuses_to_overwrite_foreign_folder(tmp_path):
    (tmp_path / "mine.txt").write_text("keep me")
    with pytest.raises(InputError):
        generate_site("tiny", 0, tmp_path)
    with pytest.raises(InputError):
        generate_site("no_such_preset", 0, tmp_path / "x")


# ---------------------------------------------------------------------------------------
# ground truth on constructed cases
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_state():
    cfg = get_preset("tiny_indoor_360")
    state, bank = build_site(cfg, np.random.default_rng([3, 0]))
    cams = reference_cameras(cfg, state)
    return state, DeviceTextures(bank), cams


def _visible_object(state, cams, min_px=150):
    best = None
    for cam in cams:
        ids, _ = id_depth(state, cam)
        for o in state.movable:
            n = int((ids == o.id).sum())
            if n >= min_px and (best is None or n > best[2]):
                best = (o, cam, n)
    assert best is not None, "no movable object well visible in the tiny scene"
    return best


def test_removed_object_flags_exactly_its_former_pixels(tiny_state):
    state, tex, cams = tiny_state
    obj, cam, npx = _visible_object(state, cams)
    post = state.with_objects([o for o in state.objects if o.id != obj.id])
    mask = change_mask(state, post, cam)
    ids_pre, d_pre = id_depth(state, cam)
    _, d_post = id_depth(post, cam)
    assert mask.sum() == npx == (ids_pre == obj.id).sum()
    # independent geometric check: the first-hit depth changes exactly where the object was
    np.testing.assert_array_equal(mask, d_pre != d_post)
    # colours change inside the footprint; outside only its shadow may change, never flagged
    a, b = render_linear(state, cam, tex, ss=1), render_linear(post, cam, tex, ss=1)
    diff = np.abs(a - b).max(-1) > 1e-6
    assert diff[mask].mean() > 0.99


def test_moved_object_flags_both_positions(tiny_state):
    state, tex, cams = tiny_state
    obj, cam, _ = _visible_object(state, cams)
    moved = replace(obj, position=(obj.position[0] + 0.4, obj.position[1] - 0.3, 0.0), yaw=obj.yaw + 0.5)
    post = state.with_objects([o for o in state.objects if o.id != obj.id] + [moved])
    mask = change_mask(state, post, cam)
    ids_pre, d_pre = id_depth(state, cam)
    ids_post, d_post = id_depth(post, cam)
    np.testing.assert_array_equal(mask, (ids_pre == obj.id) | (ids_post == obj.id))
    assert (mask >= (d_pre != d_post)).all()      # every depth change is inside the mask
    assert (mask & ~(ids_pre == obj.id)).any() and (mask & ~(ids_post == obj.id)).any()


def test_recoloured_object_flags_exactly_its_visible_pixels(tiny_state):
    state, tex, cams = tiny_state
    obj, cam, npx = _visible_object(state, cams)
    parts = tuple(replace(p, material=replace(p.material, tint=(p.material.tint[0] * 0.7,) + p.material.tint[1:]))
                  for p in obj.parts)
    post = state.with_objects([o for o in state.objects if o.id != obj.id] + [replace(obj, parts=parts)])
    assert changed_object_ids(state, post) == {obj.id}
    mask = change_mask(state, post, cam)
    assert mask.sum() == npx
    a, b = render_linear(state, cam, tex, ss=1), render_linear(post, cam, tex, ss=1)
    np.testing.assert_array_equal(mask, np.abs(a - b).max(-1) > 0)   # exactly the pixels whose colour changed


def test_moved_light_and_illumination_flag_nothing(tiny_state):
    state, tex, cams = tiny_state
    lx, ly, lz = state.light.vector
    post = replace(state, light=replace(state.light, vector=(lx - 1.5, ly + 1.0, lz), color=(0.9, 0.8, 0.6)))
    assert changed_object_ids(state, post) == set()
    for cam in cams[:3]:
        assert not change_mask(state, post, cam).any()
    a, b = render_linear(state, cams[0], tex, ss=1), render_linear(post, cams[0], tex, ss=1)
    assert (np.abs(a - b).max(-1) > 0.02).mean() > 0.2       # the images really differ (shadows moved)


def test_distractor_only_round_has_empty_masks(tmp_path):
    cfg = get_preset("tiny_outdoor_ff")
    cfg = cfg.model_copy(update={"name": "tiny_nochange", "changes": cfg.changes.model_copy(update={"n_changes": (0, 0)})})
    site = generate_site(cfg, 5, tmp_path / "site")
    m = load_manifest(site)
    assert m["changes"] == [] and len(m["distractors"]) >= 5
    masks = list((site / "gt_mask").glob("*.png"))
    assert len(masks) == cfg.capture.n_inference
    assert all(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE).max() == 0 for p in masks)
    # ...although the inference images differ from what an undisturbed capture would show
    depth = np.load(site / "inference_scene/depth/inf_0000.npy")
    assert (depth == 0).any() and (depth > 0).any()          # outdoor: sky and ground


# ---------------------------------------------------------------------------------------
# realism for the pipeline: SfM registers the reference capture
# ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_pycolmap_sfm_registers_bench_reference(tmp_path):
    import pycolmap

    site = generate_site("bench_indoor_ff", 1, tmp_path / "site")
    images = site / "reference_scene/images"
    n = len(list(images.glob("*.png")))
    db = tmp_path / "db.db"
    ext = pycolmap.FeatureExtractionOptions()
    ext.sift.max_num_features = 1024
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, extraction_options=ext,
                              device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    recs = pycolmap.incremental_mapping(db, images, tmp_path / "sparse")
    best = max((r.num_reg_images() for r in recs.values()), default=0)
    assert best >= math.ceil(0.9 * n), f"SfM registered {best}/{n} reference images"


def test_cli_reports_bad_preset_in_one_line(tmp_path):
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "flows.cli", "synth", "--preset", "nope", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "unknown synthetic preset" in res.stderr and "Traceback" not in res.stderr
    res = subprocess.run([sys.executable, "-m", "flows.cli", "synth", "--resurvey", "--out", str(tmp_path / "y")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "--resurvey needs --rounds 2" in res.stderr and not (tmp_path / "y").exists()


def test_cached_site_reuses_and_regenerates_on_version_change(tmp_path):
    from oscd_core.synthetic import cached_site

    base = get_preset("tiny_indoor_360")
    cfg = base.model_copy(update={
        "name": "micro", "capture": base.capture.model_copy(update={"width": 80, "height": 60, "n_reference": 4,
                                                                    "n_inference": 3, "n_reference_points": 200}),
        "changes": base.changes.model_copy(update={"n_changes": (1, 1), "min_views": 1})})
    site = cached_site(cfg, 2, cache_dir=tmp_path)
    manifest = site / "manifest.json"
    stamp = manifest.stat().st_mtime_ns
    assert cached_site(cfg, 2, cache_dir=tmp_path) == site and manifest.stat().st_mtime_ns == stamp
    m = json.loads(manifest.read_text())
    m["generator_version"] = "0.0-old"
    manifest.write_text(json.dumps(m))
    cached_site(cfg, 2, cache_dir=tmp_path)
    assert load_manifest(site)["generator_version"] != "0.0-old"


def test_held_out_suite_has_the_dev_kinds_and_other_seeds():
    """`test`: the dev suite's kinds, none of its sites; an unknown suite is one clear error."""
    from oscd_core.synthetic import DEV_SUITE, SUITES, TEST_SUITE, suite_sites

    assert SUITES["dev"] == DEV_SUITE and SUITES["test"] == TEST_SUITE
    assert sorted(p for p, _ in TEST_SUITE) == sorted(p for p, _ in DEV_SUITE)
    assert not {s for _, s in TEST_SUITE} & {s for _, s in DEV_SUITE}
    with pytest.raises(InputError, match="unknown suite 'nope'.*'dev', 'test'"):
        suite_sites("nope")
