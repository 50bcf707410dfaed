"""3DGS training of the reference scene R_ref (METHOD.md §1, step 2; Kerbl et al. 2023).

Loss 0.8·L1 + 0.2·(1 − SSIM); Adam with the paper's per-parameter learning rates
(position lr decays exponentially and scales with the scene extent); adaptive density
control (clone small / split large Gaussians whose mean view-space gradient exceeds a
threshold, prune transparent and oversized ones), periodic opacity reset, SH degree
raised step by step. Presets: `cpu` (small images and schedule for a 2-core machine),
`paper` (the 30k-iteration schedule). One entry: `train_reference`; `Trainer` is the
reusable optimiser state, which can also train a subset of a set (the scene update,
METHOD.md §5): rows outside `active` are frozen (gradients and Adam moments zeroed for
the parameters named frozen) and density control and opacity resets never touch them.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Literal, Sequence

import numpy as np
import torch
from pydantic import BaseModel, Field
from tqdm.auto import tqdm

from ..camera import Camera, scene_extent
from ..metrics import psnr
from ..errors import InputError, ReconstructionError
from ..io import fit_max_side
from ..config import preset_values
from ..gaussians import Gaussians, rgb_to_sh
from ..render import rasterize
from .losses import photometric_loss

log = logging.getLogger(__name__)


class TrainConfig(BaseModel):
    """3DGS training settings; every constant of the paper is a named field."""

    iterations: int = 30_000
    max_side: int = Field(1600, description="training images are downscaled to this longer side")
    sh_degree: int = 3
    sh_increase_every: int = 1000
    lambda_dssim: float = 0.2
    lr_means_init: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_sh_dc: float = 2.5e-3
    lr_sh_rest: float = 2.5e-3 / 20
    lr_opacity: float = 0.05
    lr_scale: float = 5e-3
    lr_rotation: float = 1e-3
    densify_from: int = 500
    densify_until: int = 15_000
    densify_every: int = 100
    densify_grad_threshold: float = 2e-4
    percent_dense: float = Field(0.01, description="clone below, split above this fraction of the extent")
    prune_opacity: float = 0.005
    prune_screen_radius: float = Field(20.0, description="px; applied after the first opacity reset")
    prune_world_scale: float = Field(0.1, description="fraction of the extent")
    opacity_reset_every: int = 3000
    init_opacity: float = 0.1
    init_scale: float = Field(1.0, description="initial size × mean distance to 3 neighbours (3DGS: 1)")
    max_gaussians: int = Field(3_000_000, description="densification stops adding beyond this")
    holdout_every: int = Field(8, description="every k-th image is held out for PSNR (0: train on all)")
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0
    device: Literal["cpu", "cuda"] = Field("cpu", description="where the parameters and images live")
    backend: Literal["torch", "numba", "gsplat"] = Field("torch", description="rasteriser (gsplat: CUDA only)")

    @classmethod
    def preset(cls, name: str, **overrides) -> "TrainConfig":
        return cls(**{**preset_values(TRAIN_PRESETS, name, "training"), **overrides})


TRAIN_PRESETS: dict[str, dict] = {
    # the paper's schedule (GPU): 30k iterations at full resolution
    "paper": {},
    # a data-centre GPU with the project's CUDA path, paper schedule at 1008-px images
    "gpu": {"max_side": 1008, "device": "cuda", "backend": "gsplat"},
    # this project's 2-core CPU machines: small images, short schedule, no opacity reset
    "cpu": {"iterations": 1500, "max_side": 320, "sh_degree": 1, "sh_increase_every": 500,
            "densify_from": 200, "densify_until": 1000, "densify_every": 100,
            "opacity_reset_every": 100_000, "max_gaussians": 60_000, "lr_means_init": 4e-4, "backend": "numba",
            # sparse SfM points give splats that cover much of a small image: the CPU
            # rasteriser's cost grows with the (pixel, Gaussian) pairs, so start smaller
            "init_scale": 0.5},
    # unit tests: tiny images, a few hundred iterations
    "test": {"iterations": 1000, "max_side": 96, "sh_degree": 0, "densify_from": 300,
             "densify_until": 700, "densify_every": 100, "opacity_reset_every": 100_000,
             "max_gaussians": 1200, "lr_means_init": 4e-4, "backend": "numba"},
}


@dataclass
class TrainResult:
    gaussians: Gaussians
    psnr_train: float
    psnr_heldout: float | None
    seconds: float
    iterations: int
    train_views: list[int]
    heldout_views: list[int]


def resize_view(image: np.ndarray, camera: Camera, max_side: int) -> tuple[torch.Tensor, Camera]:
    """The image (as a float32 tensor) and its camera, downscaled to at most `max_side`."""
    image, camera = fit_max_side(image, camera, max_side)
    return torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32)), camera


class Trainer:
    """Parameters + Adam state + density-control statistics of one training run.

    `active` (N bool, default all): rows that density control, pruning and opacity
    resets may touch; new rows (clones, splits) are active. Inactive rows are frozen
    in the parameters `frozen_params` (default all): `mask_frozen()` zeroes their
    gradients and Adam moments, so an Adam step leaves them bit for bit unchanged.
    `next_id`: the first id densification may hand out (default: the set's max + 1)."""

    NAMES = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")
    GEOMETRY = ("means", "log_scales", "quats", "opacity_logits")

    def __init__(self, g: Gaussians, cfg: TrainConfig, extent: float, active: torch.Tensor | None = None,
                 frozen_params: Sequence[str] = NAMES, next_id: int | None = None,
                 generator: torch.Generator | None = None):
        self.cfg, self.extent = cfg, extent
        self.ids = g.ids.clone()
        self.next_id = max(g.next_id(), 0 if next_id is None else int(next_id))
        self.active = (torch.ones(len(g), dtype=torch.bool, device=g.means.device) if active is None
                       else active.clone().bool().to(g.means.device))
        self.frozen_params = tuple(frozen_params)
        self.p = {
            "means": g.means, "log_scales": g.log_scales, "quats": g.quats,
            "opacity_logits": g.opacity_logits, "sh_dc": g.sh[:, :1], "sh_rest": g.sh[:, 1:],
        }
        self.p = {k: v.detach().clone().requires_grad_(True) for k, v in self.p.items()}
        # densification's split samples come from this stream (its own, seeded from the settings,
        # unless the caller shares one between phases), so a run does not depend on what else drew
        # from torch's global generator before it in the process (e.g. a model built lazily)
        self.generator = generator if generator is not None else \
            torch.Generator(device=g.means.device).manual_seed(int(cfg.seed))
        lrs = {"means": cfg.lr_means_init * extent, "log_scales": cfg.lr_scale, "quats": cfg.lr_rotation,
               "opacity_logits": cfg.lr_opacity, "sh_dc": cfg.lr_sh_dc, "sh_rest": cfg.lr_sh_rest}
        self.opt = torch.optim.Adam([{"params": [self.p[k]], "lr": lrs[k], "name": k} for k in self.NAMES],
                                    lr=0.0, eps=1e-15)
        self._reset_stats()

    def gaussians(self) -> Gaussians:
        p = self.p
        return Gaussians(p["means"], p["log_scales"], p["quats"], p["opacity_logits"],
                         torch.cat([p["sh_dc"], p["sh_rest"]], 1), self.ids)

    def __len__(self) -> int:
        return self.p["means"].shape[0]

    @torch.no_grad()
    def mask_frozen(self) -> None:
        """Zero the gradients and Adam moments of the frozen rows (call between backward
        and `opt.step()`): with both zero, Adam's update of those rows is exactly 0."""
        self.zero_rows(~self.active, self.frozen_params)

    @torch.no_grad()
    def zero_rows(self, frozen: torch.Tensor, names: Sequence[str]) -> None:
        """Zero the gradients and Adam moments of the rows `frozen` in the parameters `names`."""
        if not frozen.any():
            return
        for group in self.opt.param_groups:
            if group["name"] not in names:
                continue
            param = group["params"][0]
            if param.grad is not None:
                param.grad[frozen] = 0.0
            st = self.opt.state.get(param)
            if st:
                st["exp_avg"][frozen] = 0.0
                st["exp_avg_sq"][frozen] = 0.0

    def _reset_stats(self) -> None:
        n, dev = len(self), self.p["means"].device
        self.grad_accum = torch.zeros(n, device=dev)
        self.denom = torch.zeros(n, device=dev)
        self.max_radii = torch.zeros(n, device=dev)

    def set_means_lr(self, step: int) -> None:
        c = self.cfg
        t = min(step / max(c.iterations, 1), 1.0)
        lr = math.exp((1 - t) * math.log(c.lr_means_init) + t * math.log(c.lr_means_final)) * self.extent
        for group in self.opt.param_groups:
            if group["name"] == "means":
                group["lr"] = lr

    def add_stats(self, out, width: int, height: int) -> None:
        vis = out.visible
        grad = out.means2d.grad
        if grad is None:
            return
        g = grad[vis] * torch.tensor([width / 2.0, height / 2.0], device=grad.device)
        self.grad_accum[vis] += g.norm(dim=-1)
        self.denom[vis] += 1
        self.max_radii[vis] = torch.maximum(self.max_radii[vis], out.radii[vis].float())

    # -- topology changes, keeping Adam's moments -------------------------------------
    def _replace(self, keep: torch.Tensor | None, new: dict[str, torch.Tensor] | None, new_ids=None) -> None:
        for group in self.opt.param_groups:
            name = group["name"]
            old = group["params"][0]
            state = self.opt.state.pop(old, None)
            data = old.detach()
            if keep is not None:
                data = data[keep]
            if new is not None:
                data = torch.cat([data, new[name]])
            param = data.clone().requires_grad_(True)
            if state:
                for key in ("exp_avg", "exp_avg_sq"):
                    s = state[key]
                    if keep is not None:
                        s = s[keep]
                    if new is not None:
                        s = torch.cat([s, torch.zeros_like(new[name])])
                    state[key] = s
                self.opt.state[param] = state
            group["params"][0] = param
            self.p[name] = param
        ids = self.ids if keep is None else self.ids[keep]
        active = self.active if keep is None else self.active[keep]
        if new_ids is not None:
            ids = torch.cat([ids, new_ids])
            active = torch.cat([active, active.new_ones(len(new_ids))])
        self.ids, self.active = ids, active

    def _new_ids(self, n: int) -> torch.Tensor:
        ids = torch.arange(self.next_id, self.next_id + n, dtype=torch.int64, device=self.ids.device)
        self.next_id += n
        return ids

    @torch.no_grad()
    def densify_and_prune(self, prune_big: bool) -> None:
        c = self.cfg
        avg = self.grad_accum / self.denom.clamp_min(1)
        big_grad = (avg >= c.densify_grad_threshold) & self.active
        scales = self.p["log_scales"].detach().exp()
        max_scale = scales.max(1).values
        small = max_scale <= c.percent_dense * self.extent
        room = max(c.max_gaussians - len(self), 0)
        clone = big_grad & small
        split = big_grad & ~small
        if int(clone.sum()) + 2 * int(split.sum()) > room:
            clone &= False
            split &= False
            log.debug("densification skipped: %d Gaussians reached the cap", len(self))
        n = len(self)
        # clone: a copy in place
        new = {k: v.detach()[clone] for k, v in self.p.items()}
        # split: two samples from the Gaussian, scaled by 1/1.6
        if split.any():
            idx = torch.nonzero(split).squeeze(1)
            rot = self.gaussians().select(idx).rotations()
            s = scales[idx]
            gen = self.generator
            samples = torch.randn(2, len(idx), 3, device=gen.device, generator=gen).to(s.device) * s
            offs = (rot[None] @ samples[..., None]).squeeze(-1)
            for k, v in self.p.items():
                rep = v.detach()[idx].repeat(2, *([1] * (v.dim() - 1)))
                if k == "means":
                    rep = rep + offs.reshape(-1, 3)
                elif k == "log_scales":
                    rep = torch.log(s.repeat(2, 1) / 1.6)
                new[k] = torch.cat([new[k], rep])
        n_new = int(clone.sum()) + 2 * int(split.sum())
        if n_new:
            # clones and split samples are new primitives; a clone's original keeps its id
            self._replace(None, new, self._new_ids(n_new))
        # prune: split originals, transparent, oversized
        keep = torch.ones(len(self), dtype=torch.bool, device=self.ids.device)
        keep[:n][split] = False
        opac = torch.sigmoid(self.p["opacity_logits"].detach())
        prunable = self.active.clone()
        keep &= (opac >= c.prune_opacity) | ~prunable
        if prune_big:
            radii = torch.cat([self.max_radii, self.max_radii.new_zeros(len(self) - n)])
            world = self.p["log_scales"].detach().exp().max(1).values
            keep &= ~((radii > c.prune_screen_radius) | (world > c.prune_world_scale * self.extent)) | ~prunable
        if len(self) and not keep.all():
            if keep.sum() == 0:
                keep[opac.argmax()] = True
            self._replace(keep, None)
        self._reset_stats()

    @torch.no_grad()
    def reset_opacity(self) -> None:
        """Clamp the opacity of the active rows to 0.01 (3DGS's periodic reset)."""
        o = self.p["opacity_logits"]
        a = self.active
        o[a] = torch.minimum(o[a], torch.logit(torch.tensor(0.01)))
        for group in self.opt.param_groups:
            if group["name"] == "opacity_logits":
                st = self.opt.state.get(group["params"][0])
                if st:
                    st["exp_avg"][a] = 0.0
                    st["exp_avg_sq"][a] = 0.0


def training_device(cfg: TrainConfig) -> torch.device:
    """The device of `cfg`, checked against its backend before any CUDA call: InputError
    when CUDA is asked for and absent, or the backend cannot run on the device."""
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise InputError("training asks for device 'cuda' but CUDA is not available here; "
                         "use the cpu preset (or --set device=cpu backend=torch)")
    if cfg.backend == "gsplat" and cfg.device != "cuda":
        raise InputError("the gsplat rasteriser runs on CUDA only; set device=cuda or backend=torch")
    if cfg.backend == "numba" and cfg.device != "cpu":
        raise InputError("the numba rasteriser runs on the CPU only; set backend=gsplat or torch on CUDA")
    return torch.device(cfg.device)


def split_views(n: int, holdout_every: int) -> tuple[list[int], list[int]]:
    if holdout_every <= 0 or n < 4:
        return list(range(n)), []
    held = [i for i in range(n) if i % holdout_every == holdout_every // 2]
    return [i for i in range(n) if i not in held], held


def train_reference(images: Sequence[np.ndarray], cameras: Sequence[Camera], points: np.ndarray,
                    colors: np.ndarray | None = None, config: TrainConfig | str = "cpu",
                    init: Gaussians | None = None, progress: bool = True) -> TrainResult:
    """Train a 3DGS scene on `images` (H×W×3 float32 in [0, 1]) seen by `cameras`,
    initialised from the sparse `points` (or from `init`)."""
    cfg = TrainConfig.preset(config) if isinstance(config, str) else config
    device = training_device(cfg)
    if len(images) != len(cameras) or len(images) == 0:
        raise InputError(f"train_reference needs one camera per image (got {len(images)} images, "
                         f"{len(cameras)} cameras)")
    if init is None and (points is None or len(points) == 0):
        raise ReconstructionError("no sparse points to initialise the Gaussians from")
    rng = np.random.default_rng(cfg.seed)
    data = [resize_view(np.asarray(img, dtype=np.float32), cam, cfg.max_side) for img, cam in zip(images, cameras)]
    train_idx, held_idx = split_views(len(data), cfg.holdout_every)
    extent = scene_extent([c for _, c in data])
    if init is None:
        g = Gaussians.from_points(points, colors, sh_degree=cfg.sh_degree, init_opacity=cfg.init_opacity,
                                  scale_factor=cfg.init_scale)
    else:
        g = init.detach().with_degree(cfg.sh_degree)
    data = [(img.to(device), cam) for img, cam in data]
    tr = Trainer(g.to(device), cfg, extent)
    bg = torch.tensor(cfg.background, dtype=torch.float32, device=device)
    t0 = time.perf_counter()
    order: list[int] = []
    bar = tqdm(range(1, cfg.iterations + 1), desc="3DGS training", disable=not progress, leave=False)
    for step in bar:
        tr.set_means_lr(step)
        if not order:
            order = list(rng.permutation(train_idx))
        target, cam = data[order.pop()]
        degree = min(cfg.sh_degree, (step - 1) // cfg.sh_increase_every)
        out = rasterize(tr.gaussians(), cam, backend=cfg.backend, sh_degree=degree, background=bg)
        loss = photometric_loss(out.color, target, cfg.lambda_dssim)
        tr.opt.zero_grad(set_to_none=True)
        loss.backward()
        with torch.no_grad():
            if step <= cfg.densify_until:
                tr.add_stats(out, cam.width, cam.height)
        tr.opt.step()
        if cfg.densify_from <= step <= cfg.densify_until and step % cfg.densify_every == 0:
            tr.densify_and_prune(prune_big=step > cfg.opacity_reset_every)
        if step % cfg.opacity_reset_every == 0 and step <= cfg.densify_until:
            tr.reset_opacity()
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}", n=len(tr))
    seconds = time.perf_counter() - t0
    g = tr.gaussians().detach()
    with torch.no_grad():
        def mean_psnr(idx):
            vals = [psnr(rasterize(g, data[i][1], backend=cfg.backend, background=bg).color.clamp(0, 1), data[i][0])
                    for i in idx]
            return float(np.mean(vals)) if vals else None
        p_train = mean_psnr(train_idx)
        p_held = mean_psnr(held_idx)
    log.info("3DGS: %d Gaussians after %d iterations in %.1f s; PSNR train %.2f dB, held-out %s",
             len(g), cfg.iterations, seconds, p_train, "n/a" if p_held is None else f"{p_held:.2f} dB")
    return TrainResult(g.to("cpu"), p_train, p_held, seconds, cfg.iterations, train_idx, held_idx)
