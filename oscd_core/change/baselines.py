"""Baselines of METHOD.md §7, on the same poses and the same cues as the method.

- `pairwise`: threshold C^k per frame, no multi-view fusion;
- `mv3dcd` (CVPR 2025): binary masks from thresholds (SSIM < 0.5 structure mask,
  normalised feature difference > 0.5 feature mask), their intersection, then a change
  representation (the same frozen geometry, one value per Gaussian) fitted to those
  binary masks over all frames (L2), rendered and thresholded at 0.5;
- `nearest` (ChangeSim-style): the reference image nearest by camera pose, the same
  cues between it and the frame (no rendering), thresholded.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ..camera import Camera
from ..io import read_image
from ..gaussians import Gaussians
from .config import BaselineConfig, ChangeConfig, resolve_config
from .cues import ChangeCues, compute_cues, get_dense_features
from .fusion import adam_update
from .representation import ChangeState, ChangeView

log = logging.getLogger(__name__)


def pairwise_masks(cues: dict[str, ChangeCues], config: BaselineConfig | None = None) -> dict[str, np.ndarray]:
    """Single-view: changed where C > `pairwise_threshold`."""
    thr = (config or BaselineConfig()).pairwise_threshold
    return {n: (c.combined > thr).numpy() for n, c in cues.items()}


def mv3dcd_binary(cue: ChangeCues, config: BaselineConfig | None = None, ssim=None) -> np.ndarray:
    """MV3DCD's per-view binary mask: (SSIM < t_s) ∧ (C_feat > t_f). `ssim`: the SSIM map
    when the cues were computed without it."""
    cfg = config or BaselineConfig()
    ssim = cue.ssim if ssim is None else ssim
    if ssim is None:
        raise ValueError("mv3dcd needs the SSIM map: compute cues with keep_ssim=True, or pass the images")
    structure = ssim < cfg.mv3dcd_ssim_threshold
    feature = cue.feature > cfg.mv3dcd_feature_threshold
    return (structure & feature).numpy()


def mv3dcd_masks(geometry: Gaussians, views: list[ChangeView], cues: dict[str, ChangeCues],
                 config: ChangeConfig | str | None = None, seed: int = 0,
                 images: dict[str, np.ndarray] | None = None, renders: dict[str, np.ndarray] | None = None
                 ) -> dict[str, np.ndarray]:
    """Fit one value per Gaussian to the MV3DCD binary masks of all views, render, threshold.
    `images`/`renders` (frames and R_ref at their poses) give the SSIM maps when the cues
    do not carry them."""
    from ..metrics import ssim_map
    from .cues import _to_chw

    cfg = resolve_config(config)
    b = cfg.baselines
    fc = cfg.fusion.model_copy(update={"lr": b.mv3dcd_lr, "mask_rule": "fused",   # its masks: m > 0.5 only
                                       "support_cue": 0.0, "max_value": None, "snap_radius": 0.0,
                                       "value_sh_degree": 0, "decay_views": 0})   # its own fit: one value per Gaussian
    st = ChangeState.create(geometry, fc)
    st.views = list(views)

    def ssim_of(name: str):
        if cues[name].ssim is not None or images is None or renders is None:
            return None
        return ssim_map(_to_chw(images[name]), _to_chw(renders[name]), cfg.cues.ssim_window)

    targets = [torch.from_numpy(mv3dcd_binary(cues[v.name], b, ssim_of(v.name)).reshape(-1).astype(np.float32))
               for v in views]
    rng = np.random.default_rng(seed)
    for _ in tqdm(range(b.mv3dcd_steps if views else 0), desc="mv3dcd fit", leave=False, disable=None):
        i = int(rng.integers(0, len(views)))
        v, B = views[i], targets[i]
        W, WT = v.matrices()
        x = fc.value_offset + fc.value_scale * st.d
        m = torch.mv(W, x.clamp_min(0))
        inside = (m >= 0) & (m <= 1)
        g_m = 2.0 * (m.clamp(0, 1) - B) * inside / m.numel()
        adam_update(st, torch.mv(WT, g_m) * fc.value_scale * (x >= 0))
    return {v.name: st.mask(i) for i, v in enumerate(views)}


def nearest_reference(camera: Camera, ref_cameras: dict[str, Camera]) -> str:
    """The reference image nearest by pose: centre distance (in units of the median
    reference spacing) plus the angle between optical axes (radians)."""
    names = sorted(ref_cameras)
    C = np.stack([ref_cameras[n].center for n in names])
    Z = np.stack([ref_cameras[n].R[2] for n in names])
    if len(names) > 1:
        from scipy.spatial import cKDTree

        dd, _ = cKDTree(C).query(C, k=2)
        spacing = float(np.median(dd[:, 1])) or 1.0
    else:
        spacing = 1.0
    dist = np.linalg.norm(C - camera.center, axis=1) / spacing
    ang = np.arccos(np.clip(Z @ camera.R[2], -1, 1))
    return names[int(np.argmin(dist + ang))]


def nearest_masks(images: dict[str, np.ndarray], cameras: dict[str, Camera], ref_cameras: dict[str, Camera],
                  ref_images: dict[str, Path | np.ndarray], config: ChangeConfig | str | None = None
                  ) -> dict[str, np.ndarray]:
    """ChangeSim-style: cues between each frame and its nearest reference image."""
    import cv2

    cfg = resolve_config(config)
    feats = get_dense_features(cfg.cues)
    out = {}
    for name, img in images.items():
        ref = nearest_reference(cameras[name], ref_cameras)
        ri = ref_images[ref]
        ri = read_image(ri) if isinstance(ri, (str, Path)) else np.asarray(ri, np.float32)
        h, w = img.shape[:2]
        if ri.shape[:2] != (h, w):
            ri = cv2.resize(ri, (w, h), interpolation=cv2.INTER_AREA)
        c = compute_cues(img, ri, cfg.cues, feats)
        out[name] = (c.combined > cfg.baselines.nearest_threshold).numpy()
    return out
