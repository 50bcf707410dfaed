"""Rasterisation of Gaussian sets: one entry point, several backends (ARCHITECTURE.md).

`rasterize(gaussians, camera, backend=...)` renders colour, alpha, expected depth and
what density control needs; `blend_weights(gaussians, camera)` exports the sparse
(pixel, Gaussian, weight) triples that change fusion uses (METHOD.md §4).
Backends: `torch` (packed pairs, default, CPU/CUDA, autograd), `numba` (the 3DGS tile
rasteriser compiled for the CPU, with backward: training, the online loop's renders and
blending weights),
`tiles` (the common pure-PyTorch 16×16-tile design, kept as a benchmark baseline),
`gsplat` (CUDA kernels, imported lazily), `reference` (brute force, tests only).
"""

from __future__ import annotations

import torch

from ..camera import Camera
from ..gaussians import Gaussians
from .packed import blend_weights_packed, rasterize_packed
from .types import BlendWeights, RenderOutput

BACKENDS = ("torch", "numba", "tiles", "gsplat")


def gsplat_available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def rasterize(gaussians: Gaussians, camera: Camera, *, backend: str = "torch",
              sh_degree: int | None = None, background: torch.Tensor | None = None,
              override_color: torch.Tensor | None = None, near: float = 0.01) -> RenderOutput:
    """Render `gaussians` from `camera`.

    sh_degree: SH degree to evaluate (default: all the set has); override_color: N×C
    (or N) per-Gaussian values to blend instead of SH colours (e.g. change parameters);
    background: C values composited behind."""
    if backend == "torch":
        return rasterize_packed(gaussians, camera, sh_degree, background, override_color, near)
    if backend == "numba":
        from .numba_backend import rasterize_numba
        return rasterize_numba(gaussians, camera, sh_degree, background, override_color, near)
    if backend == "tiles":
        from .tiles import rasterize_tiles
        return rasterize_tiles(gaussians, camera, sh_degree, background, override_color, near)
    if backend == "gsplat":
        from .gsplat_backend import rasterize_gsplat
        return rasterize_gsplat(gaussians, camera, sh_degree, background, override_color, near)
    raise ValueError(f"unknown rasteriser backend {backend!r}; choose one of {BACKENDS}")


def blend_weights(gaussians: Gaussians, camera: Camera, min_weight: float = 0.0, near: float = 0.01,
                  backend: str = "auto") -> BlendWeights:
    """Sparse blending weights of one view (see `BlendWeights`). backend: `torch`,
    `numba`, or `auto` (numba for CPU tensors when it is installed, else torch)."""
    from .numba_backend import blend_weights_numba, numba_available

    if backend == "auto":
        backend = "numba" if gaussians.means.device.type == "cpu" and numba_available() else "torch"
    if backend == "numba":
        return blend_weights_numba(gaussians, camera, min_weight, near)
    if backend != "torch":
        raise ValueError(f"blend_weights: unknown backend {backend!r}; choose 'torch', 'numba' or 'auto'")
    return blend_weights_packed(gaussians, camera, min_weight, near)


__all__ = ["rasterize", "blend_weights", "BlendWeights", "RenderOutput", "BACKENDS",
           "gsplat_available"]
