"""Restricted global optimisation of the merged scene (METHOD.md §5, steps 4–5).

R_inf = (R_ref minus removed) ∪ new, trained on all the round's training frames.
Gaussians that touch no dilated changed pixel in any view ("inactive") keep their
geometry bit for bit (gradients and Adam moments zeroed) and may only adapt colour;
densification, pruning and opacity resets touch only the changed region. A per-image
colour gain + bias absorbs exposure flicker (identity at unseen poses). Replay: every
k-th step one reference view is rendered and supervised by the reference's own render
at that pose, outside the pixels of the changed region, through one learned colour
affine (the round's lighting differs from the survey's), so unchanged parts do not drift.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ..camera import Camera
from ..gaussians import Gaussians
from ..recon.losses import photometric_loss, ssim_map
from ..recon.train import Trainer
from ..render import blend_weights, rasterize
from .config import UpdateConfig
from .selective import phase_config

log = logging.getLogger(__name__)


def changed_region(gaussians: Gaussians, cameras: Sequence[Camera], masks: Sequence[np.ndarray] | None,
                   min_weight: float) -> torch.Tensor:
    """N bool: Gaussians with a blending weight ≥ min_weight at a masked pixel of any view
    (`masks` None: at any pixel, i.e. the Gaussians the cameras see)."""
    hit = torch.zeros(len(gaussians), dtype=torch.bool)
    for i, cam in enumerate(cameras):
        mask = None if masks is None else masks[i]
        if mask is not None and not mask.any():
            continue
        bw = blend_weights(gaussians, cam, min_weight=min_weight)
        if mask is None:
            hit[bw.gaussian] = True
        else:
            m = torch.from_numpy(np.ascontiguousarray(mask, bool).reshape(-1))
            hit[bw.gaussian[m[bw.pixel]]] = True
    return hit


def bake_lighting(g: Gaussians, rows: torch.Tensor, gain: torch.Tensor, bias: torch.Tensor) -> Gaussians:
    """Apply the round's colour affine c' = gain ⊙ c + bias to the SH of `rows` (exact
    for SH colours before the clamp at 0): DC becomes (gain(C0·f + ½) + bias − ½)/C0,
    higher bands are scaled by the gain."""
    from dataclasses import replace

    from ..gaussians import C0

    sh = g.sh.clone()
    r = rows.bool()
    sh[r, 0] = (gain * (C0 * sh[r, 0] + 0.5) + bias - 0.5) / C0
    sh[r, 1:] = sh[r, 1:] * gain
    return replace(g, sh=sh)


class ColorAffine(torch.nn.Module):
    """Per-image colour gain and bias, c' = g ⊙ c + b (identity at the start)."""

    def __init__(self, n: int):
        super().__init__()
        self.gain = torch.nn.Parameter(torch.ones(n, 3))
        self.bias = torch.nn.Parameter(torch.zeros(n, 3))

    def forward(self, color: torch.Tensor, i: int) -> torch.Tensor:
        return color * self.gain[i] + self.bias[i]


@dataclass
class ReplayView:
    """A reference pose, the reference's render there and the pixels replay supervises."""

    camera: Camera
    target: torch.Tensor      # H×W×3
    keep: torch.Tensor        # H×W bool: outside the changed region


def replay_views(reference: Gaussians, changed_ref: torch.Tensor, new: Gaussians, cameras: Sequence[Camera],
                 config: UpdateConfig) -> list[ReplayView]:
    """Renders of the reference at `cameras`; pixels covered (alpha > replay_active_alpha)
    by changed or removed reference Gaussians or by the new ones are left out."""
    views = []
    with torch.no_grad():
        for cam in cameras:
            out = rasterize(reference, cam, backend=config.backend)
            ind = rasterize(reference, cam, backend=config.backend,
                            override_color=changed_ref.float()[:, None]).color[..., 0]
            if len(new):
                ind = ind + rasterize(new, cam, backend=config.backend).alpha
            views.append(ReplayView(cam, out.color.clamp(0, 1), ind <= config.replay_active_alpha))
    return views


def _masked_loss(render: torch.Tensor, target: torch.Tensor, keep: torch.Tensor, lambda_dssim: float) -> torch.Tensor:
    w = keep.float()
    denom = w.sum().clamp_min(1.0)
    l1m = ((render - target).abs().mean(-1) * w).sum() / denom
    dssim = ((1 - ssim_map(render, target)) * w).sum() / denom
    return (1 - lambda_dssim) * l1m + lambda_dssim * dssim


def optimise_merged(merged: Gaussians, active: torch.Tensor, targets: Sequence[torch.Tensor],
                    cameras: Sequence[Camera], extent: float, config: UpdateConfig, next_id: int,
                    replay: Sequence[ReplayView] = (), progress: bool = True,
                    generator: torch.Generator | None = None) -> tuple[Gaussians, int, torch.Tensor]:
    """Train the merged set on the frames; returns (Gaussians, next free id, N bool
    'colour changed' over the result's rows)."""
    if config.global_iterations <= 0:
        return merged, next_id, torch.zeros(len(merged), dtype=torch.bool)
    tcfg = phase_config(config, config.global_iterations, len(merged) + config.selective_max_gaussians,
                        merged.sh_degree, lr_sh_dc=config.lr_color, lr_sh_rest=config.lr_color / 20)
    if not config.freeze_unchanged:
        active = torch.ones(len(merged), dtype=torch.bool)
    mode = config.global_color_unchanged if config.freeze_unchanged else "visible"
    color_free = config.adapt_color and mode != "none"
    frozen = Trainer.GEOMETRY + (() if color_free else ("sh_dc", "sh_rest"))
    color_ids = None                  # 'seen': ids outside the changed region whose colour may move
    if color_free and mode == "seen":
        color_ids = merged.ids[changed_region(merged, cameras, None, config.active_min_weight)]
    tr = Trainer(merged, tcfg, extent, active=active, frozen_params=frozen, next_id=next_id, generator=generator)

    def colour_fixed_rows() -> torch.Tensor | None:
        """'seen': rows whose colour stays (outside the changed region and faint); rows change
        only at densification, so this is recomputed there, not every step."""
        return None if color_ids is None else ~(tr.active | torch.isin(tr.ids, color_ids))

    fixed_color = colour_fixed_rows()
    expo, lighting, replay_affine = ColorAffine(len(targets)), ColorAffine(1), ColorAffine(1)
    groups = [{"params": list(replay_affine.parameters()), "lr": config.lr_round_lighting}]
    if config.exposure_model:
        groups += [{"params": list(expo.parameters()), "lr": config.lr_exposure},
                   {"params": list(lighting.parameters()), "lr": config.lr_round_lighting}]
    opt_extra = torch.optim.Adam(groups)
    seen: list[torch.Tensor] = []
    rng = np.random.default_rng(config.seed + 1)
    bg = torch.zeros(3)
    order: list[int] = []
    bar = tqdm(range(1, tcfg.iterations + 1), desc="update: global optimisation", disable=not progress, leave=False)
    for step in bar:
        tr.set_means_lr(step)
        if not order:
            order = list(rng.permutation(len(targets)))
        i = order.pop()
        cam = cameras[i]
        out = rasterize(tr.gaussians(), cam, backend=config.backend, background=bg)
        color = lighting(expo(out.color, i), 0) if config.exposure_model else out.color
        loss = photometric_loss(color, targets[i], config.lambda_dssim)
        tr.opt.zero_grad(set_to_none=True)
        opt_extra.zero_grad(set_to_none=True)
        loss.backward()
        with torch.no_grad():
            if step <= tcfg.densify_until:
                tr.add_stats(out, cam.width, cam.height)
            seen.append(torch.unique(tr.ids[out.visible]))   # by id: densification reorders rows
        if replay and config.replay_every > 0 and step % config.replay_every == 0:
            rv = replay[(step // config.replay_every) % len(replay)]
            rout = rasterize(tr.gaussians(), rv.camera, backend=config.backend, background=bg)
            rloss = config.replay_weight * _masked_loss(replay_affine(rout.color, 0), rv.target, rv.keep,
                                                        config.lambda_dssim)
            rloss.backward()
        tr.mask_frozen()
        if fixed_color is not None:
            tr.zero_rows(fixed_color, ("sh_dc", "sh_rest"))
        tr.opt.step()
        opt_extra.step()
        if tcfg.densify_from <= step <= tcfg.densify_until and step % tcfg.densify_every == 0:
            tr.densify_and_prune(prune_big=False)
            fixed_color = colour_fixed_rows()
        if config.opacity_reset_at and step == config.opacity_reset_at:
            if config.reset_all_opacity:
                kept, tr.active = tr.active, torch.ones(len(tr), dtype=torch.bool)
                tr.reset_opacity()
                tr.active = kept
            else:
                tr.reset_opacity()
        if step % 25 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}", n=len(tr))
    g = tr.gaussians().detach()
    if config.exposure_model:
        rows = torch.isin(g.ids, torch.cat(seen)) if seen else torch.zeros(len(g), dtype=torch.bool)
        if not color_free:
            rows &= tr.active
        elif fixed_color is not None:
            rows &= ~fixed_color
        g = bake_lighting(g, rows, lighting.gain.detach()[0], lighting.bias.detach()[0])
    log.info("update: global optimisation, %d → %d Gaussians (%d in the changed region) in %d steps",
             len(merged), len(g), int(tr.active.sum()), tcfg.iterations)
    return g, tr.next_id, tr.active.clone()
