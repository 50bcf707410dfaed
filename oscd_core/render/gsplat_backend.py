"""The `gsplat` backend: nerfstudio's CUDA kernels behind the common `rasterize` contract.

Imported lazily (gsplat has no CPU path); the package imports and tests without it.
gsplat returns alpha-normalised expected depth; it is multiplied back by alpha here so
that every backend returns Σ wᵢ zᵢ.
"""

from __future__ import annotations

import torch

from ..camera import Camera
from ..errors import OscdError
from ..gaussians import Gaussians
from .types import RenderOutput


def rasterize_gsplat(gaussians: Gaussians, camera: Camera, sh_degree=None, background=None,
                     override_color=None, near: float = 0.01) -> RenderOutput:
    try:
        from gsplat import rasterization
    except ImportError as exc:
        raise OscdError("the gsplat backend needs the gsplat package and CUDA "
                        "(pip install 'oscd[gpu]'); use backend='torch' on CPU") from exc
    if gaussians.device.type != "cuda":
        raise OscdError("the gsplat backend renders CUDA tensors only; move the Gaussians with .to('cuda')")
    dev, dt = gaussians.device, gaussians.means.dtype
    viewmat = torch.as_tensor(camera.world_to_camera, dtype=dt, device=dev)[None]
    K = torch.as_tensor(camera.K, dtype=dt, device=dev)[None]
    if override_color is not None:
        colors = override_color if override_color.dim() == 2 else override_color[:, None]
        degree = None
    else:
        colors = gaussians.sh
        degree = gaussians.sh_degree if sh_degree is None else min(sh_degree, gaussians.sh_degree)
    bg = None if background is None else background.to(dev, dt)[None]
    render, alpha, meta = rasterization(
        gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities, colors,
        viewmat, K, camera.width, camera.height, near_plane=near, eps2d=0.3, sh_degree=degree,
        packed=False, backgrounds=bg, render_mode="RGB+ED")
    means2d = meta["means2d"][0]
    if means2d.requires_grad:
        means2d.retain_grad()
    radii = meta["radii"][0]
    if radii.dim() == 2:  # newer gsplat: per-axis radii
        radii = radii.max(-1).values
    alpha = alpha[0, ..., 0]
    color = render[0, ..., :-1]
    depth = render[0, ..., -1] * alpha
    visible = radii > 0
    return RenderOutput(color, alpha, depth, radii.int(), visible, means2d, 0)
