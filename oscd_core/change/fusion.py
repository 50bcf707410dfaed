"""Multi-view fusion of change cues into R_change by optimising L_SSF (METHOD.md §4).

Two interchangeable paths compute L_SSF and ∂L/∂d at a view:
- `sparse` (the CPU fast path): with frozen geometry m = W_view·c is linear in c, so
  W_view (pixels × Gaussians, CSR) is built once per frame from one forward
  rasterisation, and a step is one sparse product, an element-wise loss with its
  hand-written gradient, and one product with Wᵀ — no re-rasterisation;
- `autograd` (the reference): rasterise R_change with `override_color = c` and
  back-propagate through the rasteriser.
Adam (explicit, so its state lives in the picklable `ChangeState`) updates d.
Schedules: `fuse_frame` (online: n_iter steps, each on the current frame with
probability 1/3, else a uniformly drawn frame of [0, k], from a reservoir sample of
the views once the round outgrows it), `optimise` (uniform over all frames, in random
blocks of views for long rounds: post-refinement and offline mode).
"""

from __future__ import annotations

import itertools
import logging
import math

import torch
from tqdm.auto import tqdm

from ..camera import Camera
from ..render import blend_weights, rasterize
from .config import FusionConfig
from .densify import effective_render, effective_transpose, split_step
from .lobe import lobe_gradient
from .representation import (ChangeState, ChangeView, activate, change_values, lobe_weight, pre_values,
                             ssf_loss, value_ceiling, value_floor)
from .step import available as fused_available, fused_step

log = logging.getLogger(__name__)


def make_view(state: ChangeState, name: str, camera: Camera, cue: torch.Tensor,
              min_weight: float | None = None) -> ChangeView:
    """The fusion record of one frame: W_view from one forward pass of the frozen geometry."""
    mw = state.config.min_weight if min_weight is None else min_weight
    bw = blend_weights(state.geometry, camera, min_weight=mw)
    return ChangeView.from_weights(name, camera, cue, bw)


def loss_and_grad_sparse(view: ChangeView, d: torch.Tensor, config: FusionConfig, extra=None,
                         at: tuple | None = None) -> tuple[float, torch.Tensor]:
    """L_SSF at `view` and ∂L/∂d by sparse products (explicit gradient); `extra`: the view's
    (D, Dᵀ) of split Gaussians (`ChangeState.split_matrices`); `at`: (means, camera centre) of
    the view (`ChangeState.lobe_at`) when d carries the direction lobe (N×4)."""
    if d.dim() == 2 and at is None:
        raise ValueError("d of N×4 carries the direction lobe: pass at=state.lobe_at(view)")
    x = pre_values(d, config, at)
    c = activate(x, config, lobe=d.dim() == 2)
    m = effective_render(view, c, extra)
    M = torch.sigmoid(m.clamp(0.0, 1.0))
    C = view.cue
    P = m.numel()
    mean_m = M.mean()
    loss = (C * (1.0 - M)).mean()
    g_M = -C
    lam = config.regulariser_strength()
    if lam > 0.0:
        loss = loss + lam * torch.log1p(mean_m * mean_m)
        g_M = g_M + lam * 2.0 * mean_m / (1.0 + mean_m * mean_m)
    inside = (m >= 0.0) & (m <= 1.0)
    g_m = g_M * (M * (1.0 - M)) * inside / P
    g_c = effective_transpose(view, g_m, d.shape[0], extra)
    if d.dim() == 1:
        return float(loss), g_c * config.value_scale * (x >= 0.0)
    live = x >= 0.0
    if config.max_value is not None:
        live &= x <= config.max_value
    return float(loss), lobe_gradient(at[0], at[1], g_c * live, config.value_scale, lobe_weight(config))


def loss_and_grad_autograd(state: ChangeState, view: ChangeView, d: torch.Tensor, backend: str = "torch"
                           ) -> tuple[float, torch.Tensor]:
    """L_SSF at `view` and ∂L/∂d by autograd through the rasteriser (the reference path)."""
    cfg = state.config
    if state.splits is not None and state.splits.batches:
        raise ValueError("the autograd fusion path renders R_ref's geometry: it has no split Gaussians "
                         "(fusion.split_min_fraction must be 0 with fusion.path 'autograd')")
    dd = d.detach().clone().requires_grad_(True)
    c = change_values(dd, cfg, state.lobe_at(view))
    out = rasterize(state.geometry, view.camera, backend=backend, override_color=c[:, None])
    m = out.color[..., 0].reshape(-1)
    loss = ssf_loss(view.cue, m, cfg.regulariser_strength())
    loss.backward()
    return float(loss.detach()), dd.grad.detach()


def adam_update(state: ChangeState, grad: torch.Tensor) -> None:
    """One Adam step on d (same arithmetic as torch.optim.Adam; with `fusion.decay_views`, each
    Gaussian's step scaled by `ChangeState.step_scale`)."""
    cfg = state.config
    state.step += 1
    b1, b2 = cfg.beta1, cfg.beta2
    state.exp_avg.mul_(b1).add_(grad, alpha=1 - b1)
    state.exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1 - b2)
    bc1 = 1 - b1 ** state.step
    bc2 = 1 - b2 ** state.step
    denom = (state.exp_avg_sq.sqrt() / math.sqrt(bc2)).add_(cfg.adam_eps)
    scale = state.step_scale()
    if scale is None:
        state.d.addcdiv_(state.exp_avg, denom, value=-cfg.lr / bc1)
    else:   # each Gaussian's own step size (`fusion.decay_views`)
        state.d.sub_(state.exp_avg / denom * scale * (cfg.lr / bc1))
    d0 = state.d if state.d.dim() == 1 else state.d[:, 0]   # the projections bound the constant term
    if cfg.project_values:
        d0.clamp_(min=value_floor(cfg))
    if cfg.max_value is not None:
        d0.clamp_(max=value_ceiling(cfg))


def fusion_step(state: ChangeState, i: int, path: str | None = None, backend: str = "torch") -> float:
    """One Adam step of L_SSF at view i; returns the loss. The sparse path runs compiled
    (`step.fused_step`) unless Gaussians were split; `loss_and_grad_sparse` then `adam_update`
    is the same step in torch, its reference."""
    path = path or state.config.path
    view = state.views[i]
    if path == "sparse":
        extra = state.split_matrices(i)
        if fused_available(state, view, extra):
            return fused_step(state, view)
        loss, g = loss_and_grad_sparse(view, state.d, state.config, extra, state.lobe_at(view))
    elif path == "autograd":
        loss, g = loss_and_grad_autograd(state, view, state.d, backend)
    else:
        raise ValueError(f"unknown fusion path {path!r}; choose 'sparse' or 'autograd'")
    adam_update(state, g)
    return loss


def sample_online_view(state: ChangeState, k: int | None = None) -> int:
    """Current frame k with probability `current_frame_prob`, else uniform over [0, k]: over
    the state's reservoir of views when it has one (a uniform sample of [0, k]; the same
    draws as over [0, k] while the round is no longer than the reservoir). A k beyond the
    newest view (`_peek_online_draws`: the next frame's draws) draws from today's reservoir,
    as the next frame will, but for the one member the next view may replace."""
    k = len(state.views) - 1 if k is None else k
    if state.rng.random() < state.config.current_frame_prob:
        return k
    res = state.reservoir
    if res and k >= len(state.views) - 1:
        return res[int(state.rng.integers(0, len(res)))]
    return int(state.rng.integers(0, k + 1))


def fuse_frame(state: ChangeState, n_iter: int | None = None, path: str | None = None,
               backend: str = "torch", prefetch: bool = True) -> list[float]:
    """The online fusion of the newest view: n_iter steps with the 1/3 bias to it.

    The n draws come first (the same RNG calls in the same order as drawing one per step:
    no step uses the RNG); with a spilling `ViewCache` and `prefetch`, the spilled views
    that the next frame's steps will draw are then read in the background."""
    n = state.config.n_iter if n_iter is None else n_iter
    k = len(state.views) - 1
    idx = [sample_online_view(state, k) for _ in range(n)]
    cache = state.cache
    if cache is not None and cache.folder is not None:
        cache.prefetch([state.views[i] for i in idx])
    cfg = state.config
    split_at = cfg.split_step if cfg.split_min_fraction > 0 and cfg.split_step < n else -1
    losses = []
    for s, i in enumerate(idx):
        if s == split_at:
            split_step(state, k)
        losses.append(fusion_step(state, i, path, backend))
    if prefetch and cache is not None and cache.folder is not None:
        ahead = _peek_online_draws(state, k + 1, n)
        cache.prefetch([state.views[i] for i in ahead if i <= k])
    return losses


def _peek_online_draws(state: ChangeState, k: int, n: int) -> list[int]:
    """The views that `fuse_frame` will draw for frame k (RNG copied, state unchanged)."""
    import copy

    saved = state.rng
    state.rng = copy.deepcopy(saved)
    try:
        return [sample_online_view(state, k) for _ in range(n)]
    finally:
        state.rng = saved


def _block_draws(state: ChangeState, steps: int, block: int) -> list[int]:
    """`steps` draws visiting the views in random blocks of at most `block` views: every
    block gets steps in proportion to its size, drawn uniformly within it (each view is
    drawn steps/len(views) times on average, as with uniform draws)."""
    n = len(state.views)
    order = state.rng.permutation(n)
    blocks = [order[i:i + block] for i in range(0, n, block)]
    idx, done, seen = [], 0, 0
    for members in blocks:
        seen += len(members)
        take = int(round(steps * seen / n)) - done   # cumulative rounding: never negative, sums to steps
        idx += [int(members[j]) for j in state.rng.integers(0, len(members), take)]
        done += take
    return idx


def optimise(state: ChangeState, steps: int, path: str | None = None, backend: str = "torch",
             progress: str | None = None) -> list[float]:
    """`steps` Adam steps, each on a uniformly drawn view (post-refinement, offline mode);
    a round longer than `refine_block_views` is visited in random blocks of views, so that
    a spilled round reads each view once per pass instead of once per step."""
    if not state.views or steps <= 0:
        return []
    losses = []
    bar = tqdm(total=steps, desc=progress, unit="step", leave=False, disable=None if progress else True)
    cache = state.cache
    window = 8 if cache is None or cache.capacity <= 0 else max(1, cache.capacity // 4)
    spilling = cache is not None and cache.folder is not None
    block = state.config.refine_block_views
    planned = iter(_block_draws(state, steps, block)) if 0 < block < len(state.views) else None

    def draw(n: int) -> list[int]:
        if planned is not None:
            return list(itertools.islice(planned, n))
        return [int(state.rng.integers(0, len(state.views))) for _ in range(n)]

    # the draws run a window ahead of the steps (the same RNG calls in the same order: no step
    # uses the RNG), so the spilled views of this window and the next are read meanwhile
    idx = draw(min(window, steps))
    drawn = len(idx)
    while idx:
        nxt = draw(min(window, steps - drawn))
        drawn += len(nxt)
        if spilling:
            cache.prefetch([state.views[i] for i in idx + nxt])
        for i in idx:
            losses.append(fusion_step(state, i, path, backend))
        bar.update(len(idx))
        idx = nxt
    bar.close()
    return losses
