"""Rasterisation of Gaussian sets: one entry point, several backends (ARCHITECTURE.md).

`rasterize(gaussians, camera, backend=...)` renders colour, alpha, expected depth and
what density control needs; `blend_weights(gaussians, camera)` exports the sparse
(pixel, Gaussian, weight) triples that change fusion uses (METHOD.md §4).
Backends: `torch` (packed pairs, default, CPU/CUDA, autograd), `tiles` (the common
pure-PyTorch 16×16-tile design, kept as a benchmark baseline), `gsplat` (CUDA kernels,
imported lazily), `reference` (brute force, tests only).
"""

from __future__ import annotations

import torch

from ..camera import Camera
from ..gaussians import Gaussians
from .packed import blend_weights_packed, rasterize_packed
from .types import BlendWeights, RenderOutput

BACKENDS = ("torch", "tiles", "gsplat")


def gsplat_available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def default_backend(device: torch.device | str) -> str:
    return "gsplat" if torch.device(device).type == "cuda" and gsplat_available() else "torch"


def rasterize(gaussians: Gaussians, camera: Camera, *, backend: str = "torch",
              sh_degree: int | None = None, background: torch.Tensor | None = None,
              override_color: torch.Tensor | None = None, near: float = 0.01) -> RenderOutput:
    """Render `gaussians` from `camera`.

    sh_degree: SH degree to evaluate (default: all the set has); override_color: N×C
    (or N) per-Gaussian values to blend instead of SH colours (e.g. change parameters);
    background: C values composited behind."""
    if backend == "torch":
        return rasterize_packed(gaussians, camera, sh_degree, background, override_color, near)
    if backend == "tiles":
        from .tiles import rasterize_tiles
        return rasterize_tiles(gaussians, camera, sh_degree, background, override_color, near)
    if backend == "gsplat":
        from .gsplat_backend import rasterize_gsplat
        return rasterize_gsplat(gaussians, camera, sh_degree, background, override_color, near)
    raise ValueError(f"unknown rasteriser backend {backend!r}; choose one of {BACKENDS}")


def blend_weights(gaussians: Gaussians, camera: Camera, min_weight: float = 0.0, near: float = 0.01) -> BlendWeights:
    """Sparse blending weights of one view (see `BlendWeights`)."""
    return blend_weights_packed(gaussians, camera, min_weight, near)


__all__ = ["rasterize", "blend_weights", "BlendWeights", "RenderOutput", "BACKENDS", "default_backend",
           "gsplat_available"]
