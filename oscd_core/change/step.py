"""One fusion step in compiled passes: L_SSF, ∂L/∂d and Adam (the sparse path's fast form).

`fusion.loss_and_grad_sparse` then `fusion.adam_update` write a step as some thirty torch
operations over the N Gaussians and the P pixels of a view, each a pass over memory with its
own call overhead. Here the element-wise work is four compiled loops around the two sparse
products, which stay torch's (its CSR product took 1.25 ms on dev s11's 1.3 M weights, a
compiled loop 1.8–2.5 ms):
1. `_values`: per Gaussian the value x (with the direction lobe, its term from the camera
   centre; the factor k/|centre − mean| kept for step 3) and c = activate(x); m = W·c;
2. `_pixels`: per pixel M̃ = sigmoid(clamp(m, 0, 1)), the loss, and ∂L/∂m (it needs the mean
   of M̃, the regulariser's); ∂L/∂c = Wᵀ·∂L/∂m;
3. `_gradient`: ∂L/∂d, the clamps' masks and the lobe's directions;
4. `_adam` over the flat d and moments (each Gaussian's step scaled by `ChangeState.step_scale`
   where `fusion.decay_views` is set), then `_project` of d₀.
The arithmetic is the torch step's in float32 (the loss's sums in float64), so the two agree to
rounding (tested); `fusion.fusion_step` takes this path unless `fusion.compiled` is off or
Gaussians were split.
"""


from __future__ import annotations

import math

import numpy as np
import torch

from .representation import lobe_weight, value_ceiling, value_floor

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency
    njit = None

if njit is not None:
    @njit(cache=True, nogil=True, error_model="numpy")
    def _values(d, means, center, offset, scale, k, has_max, max_value, x, c, r):
        lobe = d.shape[1] == 4
        for i in range(d.shape[0]):
            xi = offset + scale * d[i, 0]
            if lobe:
                v0 = center[0] - means[i, 0]
                v1 = center[1] - means[i, 1]
                v2 = center[2] - means[i, 2]
                s = k / max(np.sqrt(v0 * v0 + v1 * v1 + v2 * v2), np.float32(1e-12))
                r[i] = s
                xi = xi + (v0 * d[i, 1] + v1 * d[i, 2] + v2 * d[i, 3]) * s
            x[i] = xi
            ci = max(xi, np.float32(0.0))
            if lobe and has_max:
                ci = min(ci, max_value)
            c[i] = ci

    @njit(cache=True, nogil=True, error_model="numpy")
    def _pixels(m, cue, regulariser, big_m):
        one, zero = np.float32(1.0), np.float32(0.0)
        P = m.shape[0]
        data, mass = 0.0, 0.0
        for p in range(P):
            M = one / (one + np.exp(-min(max(m[p], zero), one)))
            big_m[p] = M
            data += cue[p] * (one - M)
            mass += M
        mean_m = mass / P
        loss = data / P
        reg = zero
        if regulariser > 0.0:
            loss += regulariser * math.log1p(mean_m * mean_m)
            reg = np.float32(regulariser * 2.0 * mean_m / (1.0 + mean_m * mean_m))
        inv_p = np.float32(1.0 / P)
        for p in range(P):                                   # ∂L/∂m, in M̃'s place
            M = big_m[p]
            big_m[p] = (reg - cue[p]) * (M * (one - M)) * inv_p if zero <= m[p] <= one else zero
        return loss

    @njit(cache=True, nogil=True, error_model="numpy")
    def _gradient(means, center, gc, x, r, scale, has_max, max_value, g):
        lobe = g.shape[1] == 4
        zero = np.float32(0.0)
        for i in range(g.shape[0]):
            gi = gc[i]
            if x[i] < zero or (lobe and has_max and x[i] > max_value):
                gi = zero
            g[i, 0] = gi * scale
            if lobe:
                v0 = center[0] - means[i, 0]
                v1 = center[1] - means[i, 1]
                v2 = center[2] - means[i, 2]
                s = gi * r[i]
                g[i, 1] = v0 * s
                g[i, 2] = v1 * s
                g[i, 3] = v2 * s

    @njit(cache=True, nogil=True, error_model="numpy")
    def _adam(d, m1, m2, g, b1, b2, step_size, sqrt_bc2, eps):
        a1, a2 = np.float32(1.0) - b1, np.float32(1.0) - b2
        for i in range(d.shape[0]):
            m1[i] = m1[i] * b1 + a1 * g[i]
            m2[i] = m2[i] * b2 + a2 * g[i] * g[i]
            d[i] = d[i] - step_size * (m1[i] / (np.sqrt(m2[i]) / sqrt_bc2 + eps))

    @njit(cache=True, nogil=True, error_model="numpy")
    def _adam_scaled(d, m1, m2, g, b1, b2, step_size, sqrt_bc2, eps, scale):
        """`_adam` with each element's step scaled by scale[i] (`fusion.decay_views`)."""
        a1, a2 = np.float32(1.0) - b1, np.float32(1.0) - b2
        for i in range(d.shape[0]):
            m1[i] = m1[i] * b1 + a1 * g[i]
            m2[i] = m2[i] * b2 + a2 * g[i] * g[i]
            d[i] = d[i] - step_size * scale[i] * (m1[i] / (np.sqrt(m2[i]) / sqrt_bc2 + eps))

    @njit(cache=True, nogil=True, error_model="numpy")
    def _project(d, project, floor, has_ceil, ceil):
        for i in range(d.shape[0]):
            if project:
                d[i, 0] = max(d[i, 0], floor)
            if has_ceil:
                d[i, 0] = min(d[i, 0], ceil)
else:  # pragma: no cover
    _values = _pixels = _gradient = _adam = _adam_scaled = _project = None


def available(state, view, extra) -> bool:
    """Whether `fused_step` can take this step: `fusion.compiled`, numba there, d and its moments
    contiguous float32 (updated in place through numpy views), no split Gaussians."""
    moments = (state.d, state.exp_avg, state.exp_avg_sq)
    return state.config.compiled and _adam is not None and extra is None and state.d.shape[0] == view.n_gaussians \
        and all(t.dtype == torch.float32 and t.is_contiguous() for t in moments)


def fused_step(state, view) -> float:
    """One Adam step of L_SSF at `view` on `state` (d, moments and step updated in place), the
    same step as `fusion.loss_and_grad_sparse` then `fusion.adam_update`; returns the loss."""
    cfg = state.config
    W, WT = view.matrices()
    n, f = view.n_gaussians, np.float32
    two = (lambda t: t.numpy()[:, None]) if state.d.dim() == 1 else (lambda t: t.numpy())
    d, means = two(state.d), state.geometry.means.numpy()
    center = np.asarray(view.camera.center, np.float32)
    k, has_max, max_value = f(lobe_weight(cfg)), cfg.max_value is not None, f(cfg.max_value or 0.0)
    x, c, r = np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n if d.shape[1] == 4 else 0, np.float32)
    _values(d, means, center, f(cfg.value_offset), f(cfg.value_scale), k, has_max, max_value, x, c, r)
    m = torch.mv(W, torch.from_numpy(c))
    g_m = np.empty(view.n_pixels, np.float32)
    loss = _pixels(m.numpy(), view.cue.numpy(), cfg.regulariser_strength(), g_m)
    g_c = torch.mv(WT, torch.from_numpy(g_m))
    g = np.empty(d.shape, np.float32)
    _gradient(means, center, g_c.numpy(), x, r, f(cfg.value_scale), has_max, max_value, g)
    state.step += 1
    bc1 = 1 - cfg.beta1 ** state.step
    bc2 = 1 - cfg.beta2 ** state.step
    flat = lambda t: t.numpy().reshape(-1)  # noqa: E731
    scale = state.step_scale()
    if scale is None:
        _adam(flat(state.d), flat(state.exp_avg), flat(state.exp_avg_sq), g.reshape(-1), f(cfg.beta1), f(cfg.beta2),
              f(cfg.lr / bc1), f(math.sqrt(bc2)), f(cfg.adam_eps))
    else:
        _adam_scaled(flat(state.d), flat(state.exp_avg), flat(state.exp_avg_sq), g.reshape(-1), f(cfg.beta1),
                     f(cfg.beta2), f(cfg.lr / bc1), f(math.sqrt(bc2)), f(cfg.adam_eps), flat(scale))
    _project(d, bool(cfg.project_values), f(value_floor(cfg)), has_max, f(value_ceiling(cfg) if has_max else 0.0))
    return float(loss)
