"""Masks of the scene update (METHOD.md §5, step 1): refined change masks dilated into
reconstruction targets (23×23 ellipse) and eroded for removal decisions, and the pixels
the reference does not cover (targets of new geometry too)."""

from __future__ import annotations

import cv2
import numpy as np


def _ellipse(size: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def resize_mask(mask: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize of a boolean mask to width × height."""
    m = np.asarray(mask, bool)
    if m.shape == (height, width):
        return m
    return cv2.resize(m.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0


def dilate_mask(mask: np.ndarray, size: int) -> np.ndarray:
    """Dilate a boolean mask by a size×size ellipse (size ≤ 1: unchanged)."""
    m = np.asarray(mask, bool)
    if size <= 1 or not m.any():
        return m.copy()
    return cv2.dilate(m.astype(np.uint8), _ellipse(size)) > 0


def erode_mask(mask: np.ndarray, size: int) -> np.ndarray:
    """Erode a boolean mask by a size×size ellipse (size ≤ 1: unchanged)."""
    m = np.asarray(mask, bool)
    if size <= 1 or not m.any():
        return m.copy()
    return cv2.erode(m.astype(np.uint8), _ellipse(size), borderValue=1) > 0


def scaled_kernel(size: int, side: int, kernel_side: int) -> int:
    """A kernel of `size` px stated at a `kernel_side`-px image, at a `side`-px image
    (odd, at least 3; unchanged where kernel_side is 0 or size ≤ 1)."""
    if kernel_side <= 0 or size <= 1 or side >= kernel_side:
        return size
    return max(3, int(round(size * side / kernel_side)) | 1)


def update_masks(mask: np.ndarray, dilate_px: int, erode_px: int, kernel_side: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(dilated, eroded) of one refined mask (kernels scaled to its size, `scaled_kernel`)."""
    side = max(np.shape(mask))
    return (dilate_mask(mask, scaled_kernel(dilate_px, side, kernel_side)),
            erode_mask(mask, scaled_kernel(erode_px, side, kernel_side)))


def uncovered_pixels(alpha: np.ndarray, image: np.ndarray, render: np.ndarray, threshold: float,
                     min_residual: float, kernel_side: int = 0, size: int = 5) -> np.ndarray:
    """H×W bool: parts of the site the survey never saw, where the reference covers a
    frame less than `threshold` (alpha) and the frame shows something its render lacks
    (mean |image − render| over RGB ≥ min_residual), opened by a size×size ellipse
    (scaled like the other kernels) so that single pixels at silhouettes do not count."""
    m = (np.asarray(alpha) < threshold) & (np.abs(np.asarray(image) - np.asarray(render)).mean(-1) >= min_residual)
    k = scaled_kernel(size, max(m.shape), kernel_side)
    if not m.any() or k <= 1:
        return m
    return cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, _ellipse(k)) > 0
