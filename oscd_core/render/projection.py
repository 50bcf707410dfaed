"""EWA projection of 3D Gaussians to screen-space ellipses (Kerbl et al. 2023, §4; Zwicker et al. 2002).

Shared by every rasteriser backend: camera-space means and depths, 2D means in pixel
units (pixel centres at integer + 0.5), 2D covariances with a +0.3 px² dilation, their
inverses (conics), opacities, view-dependent colours, and the pixel extent in which a
Gaussian's alpha can reach 1/255.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..camera import Camera
from ..gaussians import Gaussians

ALPHA_MIN = 1.0 / 255.0   # pairs below this alpha are skipped (3DGS)
ALPHA_MAX = 0.99          # alpha cap (3DGS)
T_MIN = 1e-4              # compositing stops before transmittance drops below this (3DGS)
DILATION = 0.3            # px² added to the 2D covariance (3DGS low-pass filter)


@dataclass
class Projected:
    """Per-Gaussian screen-space quantities (all N rows; `valid` marks usable ones)."""

    means2d: torch.Tensor    # N×2 pixel coordinates
    depth: torch.Tensor      # N camera-space z
    conic: torch.Tensor      # N×3 (a, b, c) of the inverse 2D covariance [[a, b], [b, c]]
    cov2d: torch.Tensor      # N×3 (xx, xy, yy)
    opacity: torch.Tensor    # N
    color: torch.Tensor      # N×C
    valid: torch.Tensor      # N bool: in front of the near plane, positive-definite, opacity ≥ 1/255


def camera_tensors(camera: Camera, device, dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    # torch.tensor copies: a Camera's arrays may be read-only views
    R = torch.tensor(camera.R, dtype=dtype, device=device)
    t = torch.tensor(camera.t, dtype=dtype, device=device)
    center = torch.tensor(camera.center, dtype=dtype, device=device)
    return R, t, center


def jacobian_limits(camera: Camera) -> tuple[float, float]:
    """The bounds of |x/z| and |y/z| in the projection's Jacobian (3DGS: 1.3 × the half field of
    view), so that Gaussians far outside the image do not blow up their 2D covariance."""
    return 1.3 * camera.width / (2 * camera.fx), 1.3 * camera.height / (2 * camera.fy)


def project(gaussians: Gaussians, camera: Camera, sh_degree: int | None = None,
            override_color: torch.Tensor | None = None, near: float = 0.01,
            cov3d: torch.Tensor | None = None) -> Projected:
    """Project every Gaussian into `camera` (differentiable in all parameters). `cov3d`: the
    world-space covariances when already computed (`Gaussians.covariances()`; frozen geometry
    rendered at many poses computes them once)."""
    dtype, device = gaussians.means.dtype, gaussians.means.device
    R, t, center = camera_tensors(camera, device, dtype)
    p = gaussians.means @ R.T + t
    z = p[:, 2]
    valid = z > near
    zs = torch.where(valid, z, torch.ones_like(z))
    x, y = p[:, 0], p[:, 1]
    means2d = torch.stack([camera.fx * x / zs + camera.cx, camera.fy * y / zs + camera.cy], -1)

    # Jacobian of the perspective map, with 3DGS's clamping of x/z and y/z for stability.
    limx, limy = jacobian_limits(camera)
    xc = (x / zs).clamp(-limx, limx) * zs
    yc = (y / zs).clamp(-limy, limy) * zs
    zero = torch.zeros_like(zs)
    J = torch.stack([
        torch.stack([camera.fx / zs, zero, -camera.fx * xc / (zs * zs)], -1),
        torch.stack([zero, camera.fy / zs, -camera.fy * yc / (zs * zs)], -1),
    ], 1)                                            # N×2×3
    T = J @ R                                        # N×2×3
    if cov3d is None:
        cov3d = gaussians.covariances()
    cov = T @ cov3d @ T.transpose(1, 2)              # N×2×2
    cxx = cov[:, 0, 0] + DILATION
    cxy = cov[:, 0, 1]
    cyy = cov[:, 1, 1] + DILATION
    det = cxx * cyy - cxy * cxy
    valid = valid & (det > 0)
    det_s = torch.where(valid, det, torch.ones_like(det))
    conic = torch.stack([cyy / det_s, -cxy / det_s, cxx / det_s], -1)
    opacity = gaussians.opacities
    valid = valid & (opacity >= ALPHA_MIN)
    if override_color is not None:
        color = override_color if override_color.dim() == 2 else override_color[:, None]
    else:
        color = gaussians.colors(center, sh_degree)
    return Projected(means2d, z, conic, torch.stack([cxx, cxy, cyy], -1), opacity, color, valid)


def pixel_extent(proj: Projected) -> tuple[torch.Tensor, torch.Tensor]:
    """Half-widths (x, y) of the box outside which alpha < 1/255 (no grad)."""
    with torch.no_grad():
        o = proj.opacity.clamp_min(ALPHA_MIN)
        r2 = 2.0 * torch.log(o / ALPHA_MIN)       # αᵢ ≥ 1/255 ⇔ dᵀ Σ⁻¹ d ≤ r2
        ex = torch.sqrt(r2 * proj.cov2d[:, 0].clamp_min(0))
        ey = torch.sqrt(r2 * proj.cov2d[:, 2].clamp_min(0))
    return ex, ey


def pixel_boxes(proj: Projected, width: int, height: int):
    """Integer pixel box (x0, x1, y0, y1, inclusive, as floats) outside which a Gaussian's alpha
    stays below 1/255, clipped to the image; `ok` marks valid Gaussians with a non-empty box."""
    with torch.no_grad():
        ex, ey = pixel_extent(proj)
        mx, my = proj.means2d[:, 0].detach(), proj.means2d[:, 1].detach()
        x0 = torch.ceil(mx - ex - 0.5).clamp_min(0)
        x1 = torch.floor(mx + ex - 0.5).clamp_max(width - 1)
        y0 = torch.ceil(my - ey - 0.5).clamp_min(0)
        y1 = torch.floor(my + ey - 0.5).clamp_max(height - 1)
        finite = torch.isfinite(x0) & torch.isfinite(x1) & torch.isfinite(y0) & torch.isfinite(y1)
        ok = proj.valid & finite & (x1 >= x0) & (y1 >= y0)
    return x0, x1, y0, y1, ok


def screen_radius(proj: Projected) -> torch.Tensor:
    """3σ radius in pixels of the major axis (what density control prunes on)."""
    with torch.no_grad():
        a, b, c = proj.cov2d.unbind(-1)
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt((mid * mid - (a * c - b * b)).clamp_min(0.1))
        return torch.ceil(3.0 * torch.sqrt(lam))


def gaussian_alpha(proj: Projected, gidx: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Alpha of Gaussians `gidx` at pixel centres (px + 0.5, py + 0.5); also the exponent."""
    m = proj.means2d[gidx]
    dx = px.to(m.dtype) + 0.5 - m[:, 0]
    dy = py.to(m.dtype) + 0.5 - m[:, 1]
    a, b, c = proj.conic[gidx].unbind(-1)
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    alpha = (proj.opacity[gidx] * torch.exp(power)).clamp_max(ALPHA_MAX)
    return alpha, power


LOG_T_MIN = math.log(T_MIN)
