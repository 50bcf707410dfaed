"""Selective reconstruction (METHOD.md §5, step 3): the new Gaussians alone, trained on
the masked inference images I·dilate(M) with the 3DGS loss (0.8·L1 + 0.2·D-SSIM) and
density control. It models only the changed part of the scene, so it is cheap.

Background (`selective_background`): `black` (the official code) renders the new
Gaussians over black against I·dilate(M), so they also copy the unchanged surfaces
inside the dilated ring, as duplicates at guessed depths that other viewpoints see
as ghosts; `reference` composites them over the reference's render of the same view
(colour-matched to the round's lighting) against I inside dilate(M) and that render
outside: where the reference already explains the image they are not needed and fade.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ..camera import Camera
from ..gaussians import Gaussians
from ..recon.losses import photometric_loss
from ..recon.train import TrainConfig, Trainer
from ..render import rasterize
from .config import UpdateConfig

log = logging.getLogger(__name__)


def phase_config(config: UpdateConfig, iterations: int, max_gaussians: int, sh_degree: int,
                 **overrides) -> TrainConfig:
    """The 3DGS training settings of one update phase (schedule scaled to `iterations`)."""
    return TrainConfig(**overrides, iterations=iterations, sh_degree=sh_degree, sh_increase_every=10 ** 9,
                       lambda_dssim=config.lambda_dssim, lr_means_init=config.lr_means,
                       lr_means_final=config.lr_means * 0.01, densify_from=config.densify_from,
                       densify_until=int(0.8 * iterations), densify_every=config.densify_every,
                       densify_grad_threshold=config.densify_grad_threshold, opacity_reset_every=10 ** 9,
                       max_gaussians=max_gaussians, seed=config.seed, device=config.device,
                       backend=config.backend)


def new_gaussians(points: np.ndarray, colors: np.ndarray, sh_degree: int, next_id: int,
                  config: UpdateConfig) -> Gaussians:
    """Isotropic Gaussians at the seed points with ids next_id, next_id + 1, ..."""
    g = Gaussians.from_points(points, colors, sh_degree=sh_degree, init_opacity=config.new_init_opacity,
                              scale_factor=config.new_init_scale)
    g.ids = torch.arange(next_id, next_id + len(g), dtype=torch.int64)
    return g


def match_colors(render: torch.Tensor, image: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
    """`render` (H×W×3) mapped by the per-channel gain + bias that fits it to `image`
    at the `where` pixels in the least-squares sense (identity with < 16 of them)."""
    if int(where.sum()) < 16:
        return render
    a, b = render[where].double(), image[where].double()
    out = render.clone()
    for ch in range(3):
        A = torch.stack([a[:, ch], torch.ones_like(a[:, ch])], 1)
        sol = torch.linalg.lstsq(A, b[:, ch:ch + 1]).solution[:, 0]
        out[..., ch] = render[..., ch] * float(sol[0]) + float(sol[1])
    return out.clamp(0, 1)


def reconstruct_selected(new: Gaussians, targets: Sequence[torch.Tensor], masks: Sequence[torch.Tensor],
                         cameras: Sequence[Camera], extent: float, config: UpdateConfig, next_id: int,
                         progress: bool = True, backgrounds: Sequence[torch.Tensor] | None = None,
                         generator: torch.Generator | None = None) -> tuple[Gaussians, int]:
    """Train `new` alone on targets·masks (H×W×3 and H×W tensors), or composited over
    `backgrounds` (H×W×3 renders of the reference; module docstring); returns the
    trained Gaussians and the next free id (densification hands out ids from `next_id`)."""
    views = [i for i, m in enumerate(masks) if bool(m.any())]
    if len(new) == 0 or not views or config.selective_iterations <= 0:
        return new, next_id
    tcfg = phase_config(config, config.selective_iterations, config.selective_max_gaussians, new.sh_degree)
    tr = Trainer(new, tcfg, extent, next_id=next_id, generator=generator)
    if not config.learn_new_positions:
        for group in tr.opt.param_groups:
            if group["name"] == "means":
                group["lr"] = 0.0
    rng = np.random.default_rng(config.seed)
    if backgrounds is None:
        masked = [targets[i] * masks[i][..., None] for i in range(len(targets))]
    else:
        masked = [torch.where(masks[i][..., None], targets[i], backgrounds[i]) for i in range(len(targets))]
    bg = torch.zeros(3)
    order: list[int] = []
    bar = tqdm(range(1, tcfg.iterations + 1), desc="update: selective reconstruction", disable=not progress,
               leave=False)
    for step in bar:
        if config.learn_new_positions:
            tr.set_means_lr(step)
        if not order:
            order = list(rng.permutation(views))
        i = order.pop()
        out = rasterize(tr.gaussians(), cameras[i], backend=config.backend, background=bg)
        color = out.color if backgrounds is None else out.color + (1 - out.alpha)[..., None] * backgrounds[i]
        loss = photometric_loss(color, masked[i], config.lambda_dssim)
        tr.opt.zero_grad(set_to_none=True)
        loss.backward()
        with torch.no_grad():
            if step <= tcfg.densify_until:
                tr.add_stats(out, cameras[i].width, cameras[i].height)
        tr.opt.step()
        if tcfg.densify_from <= step <= tcfg.densify_until and step % tcfg.densify_every == 0:
            tr.densify_and_prune(prune_big=False)
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}", n=len(tr))
    g = tr.gaussians().detach()
    log.info("update: selective reconstruction, %d → %d new Gaussians in %d steps", len(new), len(g),
             tcfg.iterations)
    return g, tr.next_id
