"""`update_scene`: the change-guided scene update R_ref → R_inf (METHOD.md §5), one entry.

masks (dilate / erode) → the reference's colours fitted to the round's lighting (held where
only the survey's views see them) → seed points of the new geometry (changes and parts the
reference does not cover) → selective reconstruction of the new Gaussians → removal of
reference Gaussians whose surface is gone → moved objects: removed clusters that fit new ones
rigidly replace them, moved → merge → restricted global optimisation → new
Gaussians that cover, from the survey's views, what the round never saw are dropped. Returns
the updated Gaussians and a record of what happened (ids removed / added / colour-adapted,
seconds per step).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import torch

from ..camera import Camera
from ..errors import InputError
from ..gaussians import Gaussians
from ..camera import scene_extent
from ..recon.train import resize_view
from ..render import rasterize
from .appearance import fit_colors
from .config import UpdateConfig
from .masks import resize_mask, uncovered_pixels, update_masks
from .optimise import changed_region, optimise_merged, replay_views
from .relocate import relocate_moved
from .removal import select_removed
from .seed import seed_new_geometry
from .selective import match_colors, new_gaussians, reconstruct_selected
from .unseen import unseen_pixels, unsupported_new

log = logging.getLogger(__name__)


@dataclass
class UpdateResult:
    """The updated scene and what the update did.

    removed_ids: reference ids gone from the result; added_ids: ids in the result that
    the reference did not have (all > every id used before); adapted_ids: reference ids
    kept with their geometry bit for bit and only their colour changed; reshaped_ids:
    reference ids of the changed region whose geometry was optimised; next_id: the new
    high-water mark (the store's next free id); seconds: per step and total."""

    gaussians: Gaussians
    removed_ids: np.ndarray
    added_ids: np.ndarray
    adapted_ids: np.ndarray
    reshaped_ids: np.ndarray
    next_id: int
    seconds: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def _id_diff(reference: Gaussians, result: Gaussians) -> tuple[np.ndarray, ...]:
    ref_ids = reference.ids.numpy()
    out_ids = result.ids.numpy()
    removed = np.setdiff1d(ref_ids, out_ids)
    added = np.setdiff1d(out_ids, ref_ids)
    common, ri, oi = np.intersect1d(ref_ids, out_ids, return_indices=True)
    geo_same = np.ones(len(common), bool)
    for name in ("means", "log_scales", "quats", "opacity_logits"):
        a = getattr(reference, name).numpy()[ri].reshape(len(common), -1)
        b = getattr(result, name).numpy()[oi].reshape(len(common), -1)
        geo_same &= (a == b).all(1)
    k = min(reference.sh.shape[1], result.sh.shape[1])
    col_same = (reference.sh[ri, :k].numpy() == result.sh[oi, :k].numpy()).reshape(len(common), -1).all(1)
    return removed, added, common[geo_same & ~col_same], common[~geo_same]


def update_scene(reference: Gaussians, frames: Sequence[tuple[np.ndarray, Camera]],
                 masks: Sequence[np.ndarray] | Mapping[int, np.ndarray], config: UpdateConfig | str = "cpu",
                 next_id: int | None = None, reference_cameras: Sequence[Camera] = (),
                 progress: bool = True) -> UpdateResult:
    """Update `reference` (with ids) with a round's localised frames.

    frames: (H×W×3 float image in [0, 1], Camera with pose) per frame; masks: one H×W
    bool refined change mask per frame (a list in frame order, or {frame index: mask};
    a missing frame has no change); next_id: the store's id high-water mark (new ids are
    ≥ max(next_id, reference ids + 1)); reference_cameras: survey poses, for replay and
    for dropping new Gaussians that cover what the round never saw (step 6)."""
    cfg = UpdateConfig.preset(config) if isinstance(config, str) else config
    if not frames:
        raise InputError("update_scene needs at least one localised frame")
    cfg = cfg.schedule(len(frames))
    if len(reference) == 0:
        raise InputError("update_scene: the reference has no Gaussians")
    if isinstance(masks, Mapping):
        masks = [masks.get(i) for i in range(len(frames))]
    if len(masks) != len(frames):
        raise InputError(f"update_scene: {len(frames)} frames but {len(masks)} masks")
    generator = torch.Generator().manual_seed(int(cfg.seed))   # one stream for both training phases
    t = {}
    t0 = time.perf_counter()
    reference = reference.detach().to("cpu")
    if cfg.sh_degree is not None:
        reference = reference.with_degree(cfg.sh_degree)
    nid = max(reference.next_id(), 0 if next_id is None else int(next_id))

    # 1. frames at the working size, dilated / eroded masks
    data = [resize_view(np.asarray(im, np.float32), cam, cfg.max_side) for im, cam in frames]
    images = [d[0] for d in data]
    cams = [d[1] for d in data]
    raw, dil, ero = [], [], []
    for (img, cam), m in zip(data, masks):
        m = np.zeros((cam.height, cam.width), bool) if m is None else resize_mask(m, cam.width, cam.height)
        d, e = update_masks(m, cfg.dilate_px, cfg.erode_px, cfg.kernel_side)
        raw.append(m)
        dil.append(d)
        ero.append(e)
    extent = scene_extent(cams)
    t["masks"] = time.perf_counter() - t0
    n_changed = int(sum(m.sum() for m in dil))
    if n_changed == 0:
        log.info("update: no changed pixel in %d frames; the reference is kept as is", len(frames))
        return UpdateResult(reference, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
                            np.zeros(0, np.int64), nid, {**t, "total": time.perf_counter() - t0},
                            {"changed_pixels": 0})

    # the survey's views at the working size, and their pixels that no frame of the round sees
    # (anchors of the colour fit, step 6's evidence)
    t1 = time.perf_counter()
    source = reference
    work = [c.scaled(min(1.0, cfg.max_side / max(c.width, c.height))) for c in reference_cameras or ()]
    fit = cfg.adapt_color and cfg.color_fit_iterations > 0
    unseen = None
    if work and (cfg.unseen_max_weight > 0 or (fit and cfg.color_fit_anchor_weight > 0)):
        unseen = unseen_pixels(source, cams, work)
    t["unseen"] = time.perf_counter() - t1

    # 1b. the round's lighting: the reference's colours fitted to the frames outside the changes
    t1 = time.perf_counter()
    if fit:
        anchors = list(zip(work, unseen)) if unseen is not None and cfg.color_fit_anchor_weight > 0 else []
        reference = fit_colors(reference, torch.ones(len(reference), dtype=torch.bool), images, cams,
                               [~m for m in dil], cfg.color_fit_prior, cfg.color_fit_iterations,
                               anchors=anchors, anchor_weight=cfg.color_fit_anchor_weight).gaussians
    t["colors"] = time.perf_counter() - t1

    # 2. seed points of the new geometry
    t1 = time.perf_counter()
    with torch.no_grad():
        ref_depth, ref_color, uncovered = [], [], []
        for cam, im in zip(cams, images):
            out = rasterize(reference, cam, backend=cfg.backend)
            d = out.depth / out.alpha.clamp_min(1e-6)
            ref_depth.append(torch.where(out.alpha > 0.5, d, torch.full_like(d, float("nan"))).numpy())
            ref_color.append(out.color.clamp(0, 1))
            if cfg.fill_uncovered:
                uncovered.append(uncovered_pixels(out.alpha.numpy(), im.numpy(), ref_color[-1].numpy(),
                                                  cfg.uncovered_alpha, cfg.uncovered_residual, cfg.kernel_side))
    targets = [d | u for d, u in zip(dil, uncovered)] if cfg.fill_uncovered else dil
    np_images = [im.numpy() for im in images]
    seeds = seed_new_geometry(np_images, cams, targets, ref_depth, cfg)
    t["seed"] = time.perf_counter() - t1

    # 3. selective reconstruction of the new Gaussians
    t1 = time.perf_counter()
    degree = reference.sh_degree
    if len(seeds):
        new = new_gaussians(seeds.points, seeds.colors, degree, nid, cfg)
        backgrounds = None
        if cfg.selective_background == "reference":
            backgrounds = [match_colors(c, im, torch.from_numpy(~m)) for c, im, m in zip(ref_color, images, targets)]
        new, nid = reconstruct_selected(new, images, [torch.from_numpy(m) for m in targets], cams, extent, cfg,
                                        nid + len(new), progress, backgrounds, generator)
        nid = max(nid, new.next_id())
    else:
        new = reference.select(torch.zeros(len(reference), dtype=torch.bool))
    t["selective"] = time.perf_counter() - t1

    # 4. removal
    t1 = time.perf_counter()
    removed = select_removed(reference, new, cams, ero, cfg, raw)
    t["removal"] = time.perf_counter() - t1
    n_rule, n_selective = int(removed.sum()), len(new)

    # 4b. moved objects: removed clusters that fit new ones by a rigid motion replace them, moved
    t1 = time.perf_counter()
    new, removed, relocations, moved_ids, nid = relocate_moved(reference, removed, new, images, cams, targets, cfg,
                                                               max(nid, new.next_id() if len(new) else 0))
    t["relocate"] = time.perf_counter() - t1

    # 5. merge, restricted global optimisation
    t1 = time.perf_counter()
    kept = reference.select(~removed)
    merged = Gaussians.concat([kept, new]) if len(new) else kept
    active = changed_region(merged, cams, dil, cfg.active_min_weight)
    active[len(kept):] = True
    replay = []
    if cfg.replay_every > 0 and work:
        changed_ref = removed.clone()
        changed_ref[~removed] = active[:len(kept)]
        replay = replay_views(reference, changed_ref, new, work, cfg)
    t["merge"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    result, nid, _ = optimise_merged(merged, active, images, cams, extent, cfg, nid, replay, progress, generator)
    nid = max(nid, result.next_id())
    t["global"] = time.perf_counter() - t1

    # 6. new Gaussians that cover, from the survey's views, what no frame of the round saw
    t1 = time.perf_counter()
    n_unsupported = 0
    if cfg.unseen_max_weight > 0 and unseen is not None:
        on_cpu = result.detach().to("cpu")
        new_rows = ~torch.isin(on_cpu.ids, source.ids.cpu()) & ~torch.isin(on_cpu.ids, torch.from_numpy(moved_ids))
        drop = unsupported_new(on_cpu, new_rows, work, unseen, cfg.unseen_max_weight, cfg.unseen_passes)
        n_unsupported = int(drop.sum())
        if n_unsupported:
            result = result.select((~drop).to(result.device))
            log.info("update: %d new Gaussians dropped: they cover survey pixels the round never saw", n_unsupported)
    t["unseen"] += time.perf_counter() - t1
    t["total"] = time.perf_counter() - t0

    removed_ids, added_ids, adapted_ids, reshaped_ids = _id_diff(source, result)
    info = {"changed_pixels": n_changed, "uncovered_pixels": int(sum(u.sum() for u in uncovered)),
            "unseen_survey_pixels": 0 if unseen is None else int(sum(u.sum() for u in unseen)),
            "seed_points": dict(seeds.source), "new_after_selective": n_selective,
            "removed_by_rule": n_rule, "active": int(active.sum()), "replay_views": len(replay),
            "unsupported_new": n_unsupported, "moved_objects": [r.record() for r in relocations],
            "gaussians": len(result), "rule": cfg.removal_rule,
            "steps": {"selective": cfg.selective_iterations, "global": cfg.global_iterations}}
    log.info("update: %d removed, %d added, %d colour-adapted, %d reshaped; %d Gaussians; %.1f s",
             len(removed_ids), len(added_ids), len(adapted_ids), len(reshaped_ids), len(result), t["total"])
    return UpdateResult(result, removed_ids, added_ids, adapted_ids, reshaped_ids, nid,
                        {k: round(v, 3) for k, v in t.items()}, info)

