"""Camera trajectories of the synthetic captures (issue 3; METHOD.md §0–1).

Reference capture: a dense, regular survey with good SfM overlap — forward-facing:
cameras on 3 arcs (3 heights) facing the scene centre; 360°: two rings around it.
Inference capture: an independent smooth path (other radius, heights, start angle,
look-at jitter) over the same region, so changes are seen from new viewpoints.
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import Camera
from .presets import SynthConfig
from .scene import SiteState

UP = (0.0, 0.0, 1.0)

# (radius, heights of the reference rows, azimuth half-span deg, inference radius range, inference heights)
_LAYOUT = {
    ("indoor", "ff"): (4.3, (1.2, 1.6, 2.0), 38.0, (3.7, 4.6), (1.0, 2.2)),
    ("indoor", "360"): (3.0, (1.3, 1.9), 180.0, (2.55, 3.25), (1.1, 2.1)),
    ("outdoor", "ff"): (5.6, (1.6, 2.3, 3.0), 36.0, (4.9, 6.6), (1.4, 3.0)),
    ("outdoor", "360"): (6.0, (2.0, 3.0), 180.0, (5.2, 6.8), (1.6, 3.2)),
}


def intrinsics(config: SynthConfig) -> dict:
    c = config.capture
    f = (c.width / 2) / math.tan(math.radians(c.hfov_deg) / 2)
    return {"fx": f, "fy": f, "cx": c.width / 2, "cy": c.height / 2, "width": c.width, "height": c.height}


def _cam(eye, target, K) -> Camera:
    return Camera.look_at(eye, target, UP, K["fx"], K["fy"], K["cx"], K["cy"], K["width"], K["height"])


def reference_cameras(config: SynthConfig, state: SiteState) -> list[Camera]:
    """The reference survey: rows of cameras at fixed heights, all facing the scene centre."""
    radius, heights, span, _, _ = _LAYOUT[(config.site, config.mode)]
    K = intrinsics(config)
    n = config.capture.n_reference
    tx, ty, tz = state.target
    rows = len(heights)
    per_row = [n // rows + (1 if r < n % rows else 0) for r in range(rows)]
    cams = []
    for r, (h, m) in enumerate(zip(heights, per_row)):
        if config.mode == "360":
            az = 2 * math.pi * (np.arange(m) + 0.5 * r) / m
        else:
            az = np.radians(np.linspace(-span, span, m))
            if r % 2:
                az = az[::-1]      # serpentine, like a walking survey
        for a in az:
            rr = radius * (1.0 + 0.03 * r)
            eye = (tx + rr * math.sin(a), ty - rr * math.cos(a), h)
            # aim slightly above the floor-level centre, varying with the row
            cams.append(_cam(eye, (tx, ty, tz + 0.15 * (r - (rows - 1) / 2)), K))
    return cams


def inference_cameras(config: SynthConfig, state: SiteState, rng: np.random.Generator) -> list[Camera]:
    """An independent, smooth inspection path over the same region."""
    _, _, span, (r0, r1), (h0, h1) = _LAYOUT[(config.site, config.mode)]
    K = intrinsics(config)
    n = config.capture.n_inference
    tx, ty, tz = state.target
    s = np.linspace(0.0, 1.0, n)
    ph = rng.uniform(0, 2 * math.pi, 4)
    radius = r0 + (r1 - r0) * (0.5 + 0.5 * np.sin(2 * math.pi * s * rng.uniform(0.7, 1.6) + ph[0]))
    height = h0 + (h1 - h0) * (0.5 + 0.5 * np.sin(2 * math.pi * s * rng.uniform(0.8, 2.0) + ph[1]))
    if config.mode == "360":
        start = rng.uniform(0, 2 * math.pi)
        az = start + 2 * math.pi * np.arange(n) / n * (1 if rng.random() < 0.5 else -1)
    else:
        sspan = math.radians(span * rng.uniform(0.8, 0.95))
        az = np.linspace(-sspan, sspan, n) * (1 if rng.random() < 0.5 else -1)
    jit = 0.06 * math.hypot(r0, r1)
    cams = []
    for i in range(n):
        eye = (tx + radius[i] * math.sin(az[i]), ty - radius[i] * math.cos(az[i]), height[i])
        tgt = (tx + jit * math.sin(2 * math.pi * s[i] * 1.3 + ph[2]),
               ty + jit * math.cos(2 * math.pi * s[i] * 1.7 + ph[3]),
               tz + 0.5 * jit * math.sin(2 * math.pi * s[i] * 0.9 + ph[2]))
        cams.append(_cam(eye, tgt, K))
    return cams
