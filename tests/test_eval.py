"""The evaluation protocols as plain functions (oscd_core.eval): called directly, no CLI."""

import numpy as np
import pytest

from oscd_core.camera import Camera
from oscd_core.eval.detect import bench_summary, flagged_fraction, scores
from oscd_core.eval.pose import _errors


def test_flagged_fraction_counts_frames_without_a_mask_as_unflagged():
    m = np.zeros((4, 5), bool)
    m[:2] = True                                    # 10 of 20 pixels
    assert flagged_fraction({"a": m, "b": None}, ["a", "b"], (4, 5)) == pytest.approx(10 / 40)
    assert flagged_fraction({"a": m}, ["a", "c"], (4, 5)) == pytest.approx(10 / 40)
    assert flagged_fraction({}, [], (4, 5)) == 0.0


def test_scores_and_summary_are_plain_dicts():
    gt = {"a": np.eye(4, dtype=bool), "b": np.zeros((4, 4), bool)}
    s = scores({"a": np.eye(4, dtype=bool)}, gt)         # 'b' missing: an empty mask, scores 1 (both empty)
    assert s["f1"] == 1.0 and s["n_missing"] == 1 and set(s) >= {"miou", "pooled_f1", "n_images"}
    block = {"miou": 0.5, "f1": 0.6}
    scene = {"scene": "x", "online": block, "refined": block, "offline": block, "fps": 2.0,
             "baselines": {b: block for b in ("mv3dcd", "pairwise", "nearest")},
             "variants": {v: block for v in ("online_fused", "refined_fused")},
             "paper": {"online": block, "refined": block, "flagged_fraction": {"online": 0.0, "refined": 0.2}},
             "flagged_fraction": {"online": 0.1, "refined": 0.3}, "breakdown_ms": {"render": 4.0},
             "sweep": {"2": {"f1": 0.5, "fps": 3.0}}}
    other = {**scene, "scene": "y", "fps": 4.0, "flagged_fraction": {"online": 0.3, "refined": 0.1}}
    mean = bench_summary([scene, other])
    assert mean["fps"] == 3.0 and mean["flagged_fraction"] == pytest.approx({"online": 0.2, "refined": 0.2})
    assert mean["baselines"]["nearest"] == {"miou": 0.5, "f1": 0.6} and mean["sweep"]["2"]["fps"] == 3.0
    assert mean["variants"]["refined_fused"] == block and mean["paper"]["online"] == block
    assert mean["paper"]["flagged_fraction"] == pytest.approx({"online": 0.0, "refined": 0.2})


def test_pose_errors_after_alignment():
    gt = {"q": Camera.look_at([0, 0, -3], [0, 0, 0], [0, -1, 0], 100, 100, 50, 40, 100, 80)}
    identity = (1.0, np.eye(3), np.zeros(3))
    rot, trans = _errors(gt, gt, identity, extent=2.0)
    assert rot == [pytest.approx(0.0, abs=1e-6)] and trans == [pytest.approx(0.0, abs=1e-9)]
