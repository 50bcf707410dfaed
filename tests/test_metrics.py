"""Mask metrics of METHOD.md §6: per-image IoU/F1 of the change class, means over
annotated images, pooled scores, missing predictions as empty masks."""

from __future__ import annotations

import numpy as np
import pytest

from oscd_core.metrics import confusion, evaluate_masks, iou_f1, mean_scores, psnr, ssim


def test_confusion_and_scores():
    gt = np.zeros((4, 4), bool)
    gt[:2, :2] = True                       # 4 positives
    pred = np.zeros((4, 4), bool)
    pred[:2, :3] = True                     # 4 TP, 2 FP
    assert confusion(pred, gt) == (4, 2, 0)
    iou, f1 = iou_f1(4, 2, 0)
    assert iou == pytest.approx(4 / 6) and f1 == pytest.approx(8 / 10)
    assert iou_f1(0, 0, 0) == (1.0, 1.0)    # correct "no change"
    assert iou_f1(0, 3, 0) == (0.0, 0.0)


def test_evaluate_missing_counts_as_empty_and_pooled():
    gt = {"a": np.eye(4, dtype=bool), "b": np.ones((4, 4), bool), "c": np.zeros((4, 4), bool)}
    pred = {"a": np.eye(4, dtype=bool), "b": None, "c": np.zeros((4, 4), bool), "extra": np.ones((4, 4), bool)}
    s = evaluate_masks(pred, gt)
    assert s["n_images"] == 3 and s["n_missing"] == 1
    assert s["per_image"]["a"]["iou"] == 1.0 and s["per_image"]["b"]["iou"] == 0.0
    assert s["miou"] == pytest.approx((1 + 0 + 1) / 3)
    # pooled: TP 4, FP 0, FN 16
    assert s["pooled_iou"] == pytest.approx(4 / 20) and s["pooled_f1"] == pytest.approx(8 / 24)
    # an image absent from the predictions entirely is also an empty mask
    s2 = evaluate_masks({"a": np.eye(4, dtype=bool)}, gt)
    assert s2["n_missing"] == 2 and s2["miou"] == pytest.approx(s["miou"])


def test_prediction_at_other_resolution_is_resized():
    gt = {"a": np.zeros((8, 8), bool)}
    gt["a"][:4] = True
    pred = {"a": np.zeros((4, 4), bool)}
    pred["a"][:2] = True
    assert evaluate_masks(pred, gt)["miou"] == pytest.approx(1.0)


def test_mean_and_image_metrics():
    assert mean_scores([{"miou": 0.2, "f1": 0.4}, {"miou": 0.4, "f1": 0.6}]) == pytest.approx({"miou": 0.3, "f1": 0.5})
    rng = np.random.default_rng(0)
    a = rng.random((32, 32, 3)).astype(np.float32)
    assert psnr(a, a) == float("inf")
    assert psnr(a, np.clip(a + 0.1, 0, 1)) < 25
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-5)
    assert ssim(a, rng.random((32, 32, 3)).astype(np.float32)) < 0.2
