"""The direction lobe of the change values (`fusion.value_sh_degree` 1, METHOD.md §4).

With the lobe a Gaussian's change value at view v is x_v = offset + scale·d₀ + k·(dir_v·d₁…₃),
k = value_sh_scale·Y₁ and dir_v the unit vector from the Gaussian to v's camera centre. Every
fusion step needs the term k·(dir_v·d₁…₃) of all N Gaussians, and the gradient of its three
coefficients. In torch that is a handful of N×3 operations whose reductions over three columns
took 0.4–0.7 ms each on one CPU thread (N = 56,000): more than the sparse products they serve.
The compiled kernels here do it in one pass each, without materialising the directions;
`directions` is the torch formula, the reference they are tested against and the autograd
path's (differentiable) form.
"""

from __future__ import annotations

import numpy as np
import torch

try:
    from numba import njit

    @njit(cache=True, nogil=True)
    def _lobe_term(means, center, coef, k, out):
        for i in range(means.shape[0]):
            v0 = center[0] - means[i, 0]
            v1 = center[1] - means[i, 1]
            v2 = center[2] - means[i, 2]
            n = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            s = k / max(n, np.float32(1e-12))
            out[i] = (v0 * coef[i, 0] + v1 * coef[i, 1] + v2 * coef[i, 2]) * s

    @njit(cache=True, nogil=True)
    def _lobe_grad(means, center, g, k0, k, out):
        for i in range(means.shape[0]):
            v0 = center[0] - means[i, 0]
            v1 = center[1] - means[i, 1]
            v2 = center[2] - means[i, 2]
            n = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            s = g[i] * k / max(n, np.float32(1e-12))
            out[i, 0] = g[i] * k0
            out[i, 1] = v0 * s
            out[i, 2] = v1 * s
            out[i, 3] = v2 * s
except ImportError:  # pragma: no cover - numba is a dependency
    _lobe_term = _lobe_grad = None


def directions(means: torch.Tensor, center) -> torch.Tensor:
    """N×3 unit vectors from every Gaussian (N×3 means) to a camera centre (torch, differentiable
    in nothing: the geometry is frozen)."""
    to_camera = torch.as_tensor(center, dtype=means.dtype)[None] - means
    return to_camera / to_camera.norm(dim=1, keepdim=True).clamp_min(1e-12)


def lobe_term(means: torch.Tensor, center, coef: torch.Tensor, k: float) -> torch.Tensor:
    """k·(dir·coef) per Gaussian (N) for N×3 `coef`; differentiable in `coef` when it requires grad."""
    if coef.requires_grad or _lobe_term is None or coef.dtype != torch.float32:
        return k * (directions(means, center) * coef).sum(1)
    out = np.empty(len(means), np.float32)
    _lobe_term(_f32(means), _f32(center), _f32(coef), np.float32(k), out)
    return torch.from_numpy(out)


def lobe_gradient(means: torch.Tensor, center, g: torch.Tensor, k0: float, k: float) -> torch.Tensor:
    """N×4 [g·k0, g·k·dir]: the gradient of (d₀, d₁…₃) from g = ∂L/∂x per Gaussian."""
    if _lobe_grad is None or g.dtype != torch.float32:
        return torch.cat([g[:, None] * k0, g[:, None] * k * directions(means, center)], 1)
    out = np.empty((len(means), 4), np.float32)
    _lobe_grad(_f32(means), _f32(center), _f32(g), np.float32(k0), np.float32(k), out)
    return torch.from_numpy(out)


def _f32(x) -> np.ndarray:
    """float32 numpy, strided views kept as they are (a copy of d's three lobe columns cost more
    than the kernel)."""
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    return a if a.dtype == np.float32 else a.astype(np.float32)
