"""Object-level completion of the change masks (`change.segments`, issue 13): segments are the
reference's objects off the floor, a pixel's segment is its dominant Gaussian's, and a segment
the masks flag at `segment_fill` of its pixels is flagged whole (online by the views so far,
refined by all of them)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from oscd_core.camera import Camera
from oscd_core.change import ChangeState, FusionConfig, fusion
from oscd_core.change.segments import (SegmentVotes, _pixel_segments_py, complete, pixel_segments,
                                       reference_segments)
from oscd_core.gaussians import Gaussians

W, H = 64, 48
STEP = 0.08


def _grid(*axes):
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], 1)


def _scene():
    """World up is −y. A floor (y = 1), a back wall (z = 6, too large to be a segment), and two
    boxes just above the floor (0.2 m; within half the long link of it a Gaussian is on the floor):
    A at x ≈ −0.6, B at x ≈ +0.7, and a panel just in front of the wall. Returns (Gaussians, part
    per Gaussian: 0 floor, 1 wall, 2 box A, 3 box B, 4 panel)."""
    a = lambda lo, hi: np.arange(lo, hi + 1e-9, STEP)  # noqa: E731
    floor = _grid(a(-2.0, 2.0), [1.0], a(2.0, 6.0))
    wall = _grid(a(-2.0, 2.0), a(-1.5, 0.84), [6.0])
    box_a = _grid(a(-1.0, -0.2), a(0.4, 0.8), a(3.6, 4.0))
    box_b = _grid(a(0.4, 1.0), a(0.4, 0.8), a(3.6, 3.92))
    panel = _grid(a(-0.3, 0.3), a(-0.5, 0.0), [5.84])     # 2 spacings in front of the wall
    pts = np.concatenate([floor, wall, box_a, box_b, panel]).astype(np.float32)
    part = np.concatenate([np.full(len(p), k) for k, p in enumerate((floor, wall, box_a, box_b, panel))])
    rng = np.random.default_rng(0)
    g = Gaussians.from_points(pts, rng.random((len(pts), 3)), sh_degree=0, init_opacity=0.9)
    g.log_scales = torch.full_like(g.log_scales, float(np.log(0.05)))
    return g, part


def _cameras():
    return [Camera.look_at([dx, 0.2, 0.0], [0.0, 0.6, 4.0], [0, -1, 0], 60.0, 60.0, W / 2, H / 2, W, H)
            for dx in (-0.4, 0.0, 0.35)]


@pytest.fixture(scope="module")
def scene():
    g, part = _scene()
    cams = _cameras()
    return g, part, cams, reference_segments(g, cams)


def test_segments_are_the_objects_off_the_floor(scene):
    g, part, cams, seg = scene
    assert (seg[part == 0] == -1).all(), "the floor is no segment"
    assert (seg[part == 1] == -1).all(), "a component larger than segment_max_share is no segment"
    for box in (2, 3):
        labels = np.unique(seg[part == box])
        assert len(labels) == 1 and labels[0] >= 0, labels
    assert seg[part == 2][0] != seg[part == 3][0]
    # the panel stands apart from the wall at the short link only: part of the wall, no object
    assert (seg[part == 4] == -1).all()
    alone = reference_segments(g, cams, isolation_link=None)
    assert len(np.unique(alone[part == 4])) == 1 and alone[part == 4][0] >= 0
    # without cameras there is no floor: the boxes join it into one large component
    assert (reference_segments(g) == -1).all()


def test_compiled_pixel_segments_match_the_python_reference():
    rng = np.random.default_rng(3)
    P, N = 500, 40
    counts = rng.integers(0, 6, P)
    crow = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    col = rng.integers(0, N, crow[-1]).astype(np.int32)
    val = rng.random(crow[-1]).astype(np.float32)
    val[1::2] = val[::2][: len(val[1::2])]      # neighbours of equal weight: the first one wins
    segs = rng.integers(-1, 5, N).astype(np.int32)

    class View:
        pass

    v = View()
    v.crow, v.col, v.val = torch.from_numpy(crow), torch.from_numpy(col), torch.from_numpy(val)
    for w in (0.0, 0.3, 0.9):
        ref = _pixel_segments_py(crow, col, val, segs, np.float32(w))
        assert np.array_equal(pixel_segments(v, segs, w), ref)
        assert np.array_equal(pixel_segments(v, segs, w, compiled=False), ref)
    assert (ref[counts == 0] == -1).all()


def test_votes_flag_a_segment_whole_from_its_share_of_flagged_pixels():
    labels = np.array([[0, 0, 0, 0], [1, 1, 1, 1], [-1, -1, 2, 2]])
    mask = np.array([[1, 1, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]], bool)
    votes = SegmentVotes(3)
    votes.add(labels.reshape(-1), mask)
    assert votes.whole(0.5).tolist() == [True, False, False]
    assert votes.whole(0.25).tolist() == [True, True, False]   # a segment with no flagged pixel never is
    out = complete(mask, labels.reshape(-1), votes.whole(0.5))
    assert out[0].all() and out[1].tolist() == [True, False, False, False]
    assert out[2].tolist() == [True, False, False, False]       # pixels of no segment stay as they were


def _round(scene, fill, wall_patch=True):
    """Three views; the cue flags the left half of box A (and a patch of the wall), box B and
    everything else unchanged."""
    g, part, cams, seg = scene
    st = ChangeState.create(g, FusionConfig(min_weight=1e-3, segment_fill=fill, refine_keeps_online=True))
    st.segments = seg
    rng = np.random.default_rng(1)
    left = torch.from_numpy(((part == 2) & (g.means[:, 0].numpy() < -0.6)).astype(np.float32))
    wall = torch.from_numpy(((part == 1) & (np.abs(g.means[:, 0].numpy()) < 0.3)
                             & (g.means[:, 1].numpy() < -0.8)).astype(np.float32))
    online = {}
    for i, c in enumerate(cams):
        view = fusion.make_view(st, f"v{i}", c, torch.zeros(W * H))
        cover = view.render(left) + (view.render(wall) if wall_patch else 0.0)
        view.cue = torch.where(cover > 0.5, torch.tensor(1.7), torch.from_numpy(rng.uniform(0, 0.3, W * H)).float())
        st.add_view(view)
        fusion.fuse_frame(st, 40)
        online[view.name] = st.online_mask(i)
    fusion.optimise(st, 300)
    return st, online


def _footprint(st, i, part, which):
    v = st.views[i]
    return (v.render(torch.from_numpy((part == which).astype(np.float32))) > 0.5).reshape(v.height, v.width).numpy()


def test_a_half_flagged_object_is_flagged_whole_and_nothing_else_is(scene):
    _, part, _, _ = scene
    st, online = _round(scene, 0.3)
    raw = st.refined_masks(whole_segments=False)
    whole = st.refined_masks()
    cover = {"raw": [], "whole": []}
    for i, v in enumerate(st.views):
        a, b, wall = (_footprint(st, i, part, k) for k in (2, 3, 1))
        assert (whole[v.name] | raw[v.name]).sum() == whole[v.name].sum()        # it only adds
        added = whole[v.name] & ~raw[v.name]
        assert added.sum() > 0 and (added & ~a).sum() <= 0.05 * added.sum()     # ... on box A alone
        assert not (whole[v.name] & b).any()                                    # box B stays unflagged
        assert (whole[v.name] & wall).sum() == (raw[v.name] & wall).sum()         # the wall is no segment
        cover["raw"].append((raw[v.name] & a).sum() / a.sum())
        cover["whole"].append((whole[v.name] & a).sum() / a.sum())
    # (the footprint's rim: pixels where box A's weight is spread over Gaussians below segment_min_weight)
    assert max(cover["raw"]) < 0.6 and min(cover["whole"]) > 0.85, cover
    # online: view k is completed by the votes of views 1..k, its own included
    first = st.names[0]
    a0 = _footprint(st, 0, part, 2)
    assert (online[first] & a0).sum() / a0.sum() > 0.85
    # off (the paper), the same fusion gives the masks before completion
    off, online_off = _round(scene, None)
    assert torch.equal(off.d, st.d)
    assert all(np.array_equal(m, raw[n]) for n, m in off.refined_masks().items())
    assert all(np.array_equal(m, st.kept_online_masks()[n]) for n, m in online_off.items())


def test_segment_votes_survive_a_pickle_and_a_fork(scene):
    st, _ = _round(scene, 0.3, wall_patch=False)
    again = pickle.loads(pickle.dumps(st)).fork()
    assert np.array_equal(again.votes.flagged, st.votes.flagged)
    a, b = st.refined_masks(), again.refined_masks()
    assert all(np.array_equal(a[n], b[n]) for n in a)


def test_the_detector_finds_the_floor_with_the_pose_index_cameras_when_the_reference_has_none(scene):
    """A campaign's detector gets the reference Gaussians alone (no cameras) and the pose index:
    the index's survey cameras give the floor, so the segments are those of the reference with cameras."""
    from oscd_core.change import OnlineDetector
    from oscd_core.recon.reference import ReferenceScene

    g, part, cams, seg = scene

    class Index:                 # what the detector reads of a PoseIndex for the segments
        def cameras(self):
            return {f"ref_{i}": c for i, c in enumerate(cams)}

    with_cameras = OnlineDetector(ReferenceScene(g, {f"ref_{i}": c for i, c in enumerate(cams)}), None, "cpu")
    from_index = OnlineDetector(g, Index(), "cpu")
    assert np.array_equal(from_index.state.segments, with_cameras.state.segments)
    assert np.array_equal(from_index.state.segments, seg)          # the config's links are the defaults
    assert (OnlineDetector(g, None, "paper").state.segments is None)  # off in the paper preset


def test_the_texture_gate_can_spare_the_pixels_of_object_segments(scene):
    """`cues.feature_gate_region="unsegmented"`: the texture gate acts at pixels of no segment (the
    floor, the wall) and leaves C_feat at the boxes' and the panel's pixels as it is without the gate.
    A frame darkened everywhere with its texture kept is, to every local cue, a shadow."""
    from oscd_core.camera import Frame
    from oscd_core.change import ChangeConfig, OnlineDetector
    from oscd_core.recon.reference import ReferenceScene

    g, part, cams, seg = scene
    ref = ReferenceScene(g, {f"ref_{i}": c for i, c in enumerate(cams)})
    gate = {"cues.feature_texture_gate": 0.5, "cues.feature_guide_radius": 0}
    cues = {}
    for name, over in (("off", {"cues.feature_guide_radius": 0}), ("all", gate),
                       ("unsegmented", {**gate, "cues.feature_gate_region": "unsegmented"})):
        det = OnlineDetector(ref, None, ChangeConfig.preset("cpu", over))
        render, _ = det.render_reference(cams[1], det.config.fusion.min_weight)
        p = det.prepare(Frame(0.4 * render, cams[1], "f"), cams[1])
        cues[name] = p.cues.feature.reshape(-1)
        labels = pixel_segments(p.view, det.state.segments, det.config.fusion.segment_min_weight)
    on_segment = torch.from_numpy(labels >= 0)
    assert 0.05 < float(on_segment.float().mean()) < 0.8
    damped = cues["all"] < cues["off"] - 1e-4
    assert bool((damped & ~on_segment).any()) and bool((damped & on_segment).any())
    assert torch.equal(cues["unsegmented"][on_segment], cues["off"][on_segment])
    assert torch.equal(cues["unsegmented"][~on_segment], cues["all"][~on_segment])
