"""Evaluation: change-mask metrics (METHOD.md §6), image metrics, timing summaries.

Per image, on the change (positive) class only: IoU = TP/(TP+FP+FN) and
F1 = 2TP/(2TP+FP+FN), averaged over the annotated images ("mIoU", "F1" of the
paper), plus pooled over all pixels of a scene. A missing or unlocalised prediction
scores as an all-zero mask, never skipped. An image whose GT and prediction are both
empty scores `empty_score` (1.0: a correct "no change").
"""

from __future__ import annotations

from typing import Mapping

import kornia
import numpy as np
import torch


def confusion(pred: np.ndarray, gt: np.ndarray) -> tuple[int, int, int]:
    """(TP, FP, FN) of two boolean masks of the same shape."""
    p, g = np.asarray(pred, bool), np.asarray(gt, bool)
    if p.shape != g.shape:
        raise ValueError(f"mask shapes differ: prediction {p.shape}, ground truth {g.shape}")
    tp = int(np.count_nonzero(p & g))
    return tp, int(np.count_nonzero(p)) - tp, int(np.count_nonzero(g)) - tp


def iou_f1(tp: int, fp: int, fn: int, empty_score: float = 1.0) -> tuple[float, float]:
    if tp + fp + fn == 0:
        return empty_score, empty_score
    return tp / (tp + fp + fn), 2 * tp / (2 * tp + fp + fn)


def _resize_nearest(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    return cv2.resize(mask.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0


def evaluate_masks(pred: Mapping[str, np.ndarray | None], gt: Mapping[str, np.ndarray],
                   empty_score: float = 1.0) -> dict:
    """Scores of predicted masks against GT masks (keys: image names/stems).

    Every GT image counts; a prediction that is missing or None is an empty mask; a
    prediction at another resolution is resized (nearest) to the GT's. Returns miou, f1
    (per-image means), pooled_iou, pooled_f1, n_images, n_missing, per_image."""
    per, tot = {}, np.zeros(3, np.int64)
    missing = 0
    for name in sorted(gt):
        g = np.asarray(gt[name], bool)
        p = pred.get(name)
        if p is None:
            missing += 1
            p = np.zeros_like(g)
        p = np.asarray(p, bool)
        if p.shape != g.shape:
            p = _resize_nearest(p, g.shape)
        tp, fp, fn = confusion(p, g)
        tot += (tp, fp, fn)
        iou, f1 = iou_f1(tp, fp, fn, empty_score)
        per[name] = {"iou": iou, "f1": f1, "tp": tp, "fp": fp, "fn": fn}
    n = len(per)
    piou, pf1 = iou_f1(*map(int, tot), empty_score)
    return {"miou": float(np.mean([v["iou"] for v in per.values()])) if n else float("nan"),
            "f1": float(np.mean([v["f1"] for v in per.values()])) if n else float("nan"),
            "pooled_iou": piou, "pooled_f1": pf1, "n_images": n, "n_missing": missing, "per_image": per}


def mean_scores(scores: list[dict], keys=("miou", "f1")) -> dict[str, float]:
    """Mean over scenes of per-scene scores."""
    return {k: float(np.mean([s[k] for s in scores])) if scores else float("nan") for k in keys}


# ---------------------------------------------------------------------------------------
# image metrics
# ---------------------------------------------------------------------------------------
def psnr(a, b, max_val: float = 1.0) -> float:
    """PSNR (dB) of two images (arrays or tensors, any device), computed in float64."""
    a, b = (x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else x for x in (a, b))
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(max_val ** 2 / mse)


def ssim_map(a: torch.Tensor, b: torch.Tensor, window: int = 11) -> torch.Tensor:
    """Per-pixel SSIM (H×W, mean over channels) of two 1×3×H×W images in [0, 1]: Gaussian
    window σ = 1.5, 'same' padding (kornia). The change cues and `ssim` use it; the 3DGS
    training loss keeps the reference implementation's zero-padded SSIM (`recon.losses`)."""
    return kornia.metrics.ssim(a, b, window, max_val=1.0, padding="same").mean(1)[0]


def ssim(a: np.ndarray, b: np.ndarray, window: int = 11) -> float:
    """Mean SSIM of two H×W×3 images in [0, 1] (`ssim_map` averaged)."""
    ta = torch.from_numpy(np.ascontiguousarray(a, np.float32)).permute(2, 0, 1)[None]
    tb = torch.from_numpy(np.ascontiguousarray(b, np.float32)).permute(2, 0, 1)[None]
    return float(ssim_map(ta, tb, window).mean())


def timing_summary(timings: list[dict[str, float]], modules) -> dict[str, float]:
    """Mean milliseconds per module over frames (the paper's Table 2)."""
    return {m: float(np.mean([t.get(m, 0.0) for t in timings])) if timings else 0.0 for m in modules}
