"""The `.splat` file that web Gaussian-splat viewers open (antimatter15's layout).

32 bytes per Gaussian, no header: position float32×3, scale float32×3 (linear, not log),
colour RGBA uint8×4 (the degree-0 SH colour and the activated opacity), rotation uint8×4
(the unit quaternion w, x, y, z mapped from [-1, 1] to 0..255 as q·128 + 128). Rows are
sorted by size × opacity (exp(Σ log-scales) · opacity), largest first, so a streaming
viewer draws the big opaque ones first. View-dependent colour (SH degree ≥ 1) is dropped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .gaussians import Gaussians, sh_to_rgb
from .io import to_uint8

RECORD = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rotation", "u1", 4)])
assert RECORD.itemsize == 32


def encode_splat(means: np.ndarray, scales: np.ndarray, quats: np.ndarray, rgb: np.ndarray,
                 opacities: np.ndarray) -> bytes:
    """The .splat bytes of N Gaussians given with activated values: linear scales N×3,
    quaternions N×4 (w, x, y, z; normalised here), colours N×3 and opacities N in [0, 1]."""
    means, scales = np.asarray(means, np.float32), np.asarray(scales, np.float32)
    rgb, alpha = np.asarray(rgb, np.float32), np.asarray(opacities, np.float32).reshape(-1)
    q = np.asarray(quats, np.float64)
    n = len(means)
    for name, a, shape in (("means", means, (n, 3)), ("scales", scales, (n, 3)), ("quats", q, (n, 4)),
                           ("rgb", rgb, (n, 3)), ("opacities", alpha, (n,))):
        if a.shape != shape:
            raise ValueError(f".splat needs {name} of shape {shape}, got {a.shape}")
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    order = np.argsort(-(scales.astype(np.float64).prod(1) * alpha), kind="stable")
    out = np.empty(n, RECORD)
    out["position"] = means[order]
    out["scale"] = scales[order]
    out["rgba"][:, :3] = to_uint8(rgb[order])
    out["rgba"][:, 3] = to_uint8(alpha[order])
    out["rotation"] = np.clip(np.rint(q[order] * 128.0 + 128.0), 0, 255).astype(np.uint8)
    return out.tobytes()


def decode_splat(data: bytes) -> dict[str, np.ndarray]:
    """The arrays of a .splat file: means, scales, rgb, opacities in [0, 1], quats (w, x, y, z)."""
    if len(data) % RECORD.itemsize:
        raise ValueError(f"a .splat file is a whole number of 32-byte records; this one has {len(data)} bytes")
    rec = np.frombuffer(data, RECORD)
    return {"means": rec["position"].copy(), "scales": rec["scale"].copy(),
            "rgb": rec["rgba"][:, :3] / np.float32(255), "opacities": rec["rgba"][:, 3] / np.float32(255),
            "quats": (rec["rotation"].astype(np.float32) - 128) / 128}


def gaussians_to_splat(g: Gaussians, rgb: np.ndarray | torch.Tensor | None = None) -> bytes:
    """The .splat bytes of a Gaussian set; `rgb` (N×3 in [0, 1]) overrides its colours."""
    colours = sh_to_rgb(g.sh[:, 0]).clamp(0, 1) if rgb is None else torch.as_tensor(rgb)
    with torch.no_grad():
        return encode_splat(g.means.cpu().numpy(), g.scales.cpu().numpy(), g.quats.cpu().numpy(),
                            colours.detach().cpu().numpy(), g.opacities.cpu().numpy())


def save_splat(g: Gaussians, path: str | Path, rgb=None) -> None:
    Path(path).write_bytes(gaussians_to_splat(g, rgb))
