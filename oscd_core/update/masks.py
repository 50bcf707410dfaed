"""Masks of the scene update (METHOD.md §5, step 1): refined change masks dilated into
reconstruction targets (23×23 ellipse) and eroded for removal decisions."""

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


def update_masks(mask: np.ndarray, dilate_px: int, erode_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(dilated, eroded) of one refined mask."""
    return dilate_mask(mask, dilate_px), erode_mask(mask, erode_px)
