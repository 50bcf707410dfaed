"""Benchmark protocol of the change-guided scene update (METHOD.md §5.6; issue 11).

Per PASLCD-layout scene with a trained reference: every 5th inference frame is held
out (used by no method), then on the same data side by side: (a) the reference as is,
(b) 3DGS from scratch on the inference training frames (same training preset, its full
schedule, initialised from the inference model's points), (c) the paper-faithful update
(`paper` preset), (d) this project's update (`cpu`/`gpu` preset). Per method: PSNR /
SSIM / LPIPS (VGG) on the held-out frames, PSNR inside and outside the GT change
masks, Gaussians, seconds. Fading: PSNR at reference views against the reference
images, over the pixels that no Gaussian seen by an inference frame renders, relative
to the reference itself (positive = the method lost that much there); on a synthetic site
the image hulls of the round's changed objects (3D boxes from its manifest) are left out:
there the survey photo no longer shows the site, so a correct update differs from it
(`fading_db_all_unseen` keeps them).

Masks fed to the updates are the GT masks by default (`masks=None`): the benchmark
measures the update, not detection; pass {frame stem: H×W bool} for detected masks.
Poses are the inference model's (GT for the synthetic scenes).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from ..camera import Camera
from ..change.scene import SceneLayout
from ..errors import InputError
from ..gaussians import Gaussians
from ..io import list_images, load_gt_masks, read_colmap_model, read_image
from ..metrics import psnr, ssim
from ..recon.train import TrainConfig, resize_view, train_reference
from ..render import rasterize
from ..synthetic.generate import load_manifest
from ..update import UpdateConfig, update_scene
from ..update.masks import resize_mask
from ..update.unseen import unseen_pixels
from .campaign import changes_hull

log = logging.getLogger(__name__)

METHODS = ("reference", "scratch", "paper", "ours", "variant")   # "variant": ours with other settings, if asked
METRICS = ("psnr", "ssim", "lpips", "psnr_changed", "psnr_unchanged", "gaussians", "seconds")
_LPIPS_WARNED = False


def _lpips(a: np.ndarray, b: np.ndarray) -> float | None:
    global _LPIPS_WARNED
    try:
        from ..lpips import lpips
    except ImportError:
        if not _LPIPS_WARNED:
            log.warning("oscd_core.lpips is not available: LPIPS is reported as None")
            _LPIPS_WARNED = True
        return None
    return float(lpips(a, b, net="vgg"))


def _masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float | None:
    return psnr(a[mask], b[mask]) if mask.any() else None


def _mean(values) -> float | None:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else None


def _render(g: Gaussians, cam: Camera, backend: str) -> np.ndarray:
    with torch.no_grad():
        return rasterize(g, cam, backend=backend).color.clamp(0, 1).numpy()


def image_scores(g: Gaussians, views: list[tuple[np.ndarray, Camera, np.ndarray]], backend: str,
                 with_lpips: bool = True) -> dict:
    """Mean PSNR / SSIM / LPIPS and PSNR inside / outside the masks over (image, camera, GT mask) views."""
    rows = []
    for image, cam, mask in views:
        out = _render(g, cam, backend)
        rows.append({"psnr": psnr(out, image), "ssim": ssim(out, image),
                     "lpips": _lpips(out, image) if with_lpips else None,
                     "psnr_changed": _masked_psnr(out, image, mask),
                     "psnr_unchanged": _masked_psnr(out, image, ~mask)})
    return {k: _mean(r[k] for r in rows) for k in ("psnr", "ssim", "lpips", "psnr_changed", "psnr_unchanged")}


def _pooled_psnr(g: Gaussians, views, mask_sets, backend: str) -> list[float | None]:
    """Per set of masks (one H×W bool per view): the PSNR of `g`'s renders against the images
    over the masked pixels of every view, pooled (None: no pixel); each view is rendered once."""
    a, b = [[] for _ in mask_sets], [[] for _ in mask_sets]
    for k, (image, cam) in enumerate(views):
        masks = [s[k] for s in mask_sets]
        if not any(m.any() for m in masks):
            continue
        r = _render(g, cam, backend)
        for j, m in enumerate(masks):
            if m.any():
                a[j].append(r[m])
                b[j].append(image[m])
    return [psnr(np.concatenate(x), np.concatenate(y)) if x else None for x, y in zip(a, b)]


def _load_views(folder: Path, cameras: dict[str, Camera], max_side: int):
    names = [p for p in list_images(folder) if p.name in cameras]
    views = []
    for p in names:
        img, cam = resize_view(read_image(p), cameras[p.name], max_side)
        views.append((p.stem, img.numpy(), cam))
    return views


def _scratch(frames, model, tcfg: TrainConfig, cache_dir, progress: bool) -> tuple[Gaussians, float]:
    """Method (b): 3DGS from scratch on the training frames (cached by the preset's hash)."""
    key = "scratch_" + hashlib.sha256((tcfg.model_dump_json() + str(len(frames))).encode()).hexdigest()[:12]
    ply = json_path = None
    if cache_dir is not None:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        ply, json_path = Path(cache_dir) / f"{key}.ply", Path(cache_dir) / f"{key}.json"
        if ply.is_file() and json_path.is_file():
            log.info("bench update: from-scratch 3DGS from the cache %s", ply)
            return Gaussians.load_ply(ply), float(json.loads(json_path.read_text())["seconds"])
    t0 = time.perf_counter()
    res = train_reference([f for f, _ in frames], [c for _, c in frames], model.points, model.colors, tcfg,
                          progress=progress)
    seconds = time.perf_counter() - t0
    if ply is not None:
        res.gaussians.save_ply(ply)
        json_path.write_text(json.dumps({"seconds": seconds, "iterations": res.iterations}))
    return res.gaussians, seconds


def benchmark_update_scene(scene: str | Path, reference: Gaussians, train_preset: str | TrainConfig = "cpu",
                           update_presets: Mapping[str, str | UpdateConfig] | None = None,
                           masks: Mapping[str, np.ndarray] | None = None, holdout_every: int = 5,
                           with_lpips: bool = True, cache_dir: str | Path | None = None,
                           progress: bool = False) -> dict:
    """(a)–(d) of the protocol on one scene; returns {method: {metric: value}, "fading_db":
    {method: dB}, "fading_db_all_unseen", "n_train", "n_heldout", "n_fading_pixels", "n_unseen_pixels",
    "update": {method: info}}.
    cache_dir: keeps method (b)'s Gaussians and seconds there (`scratch_<hash>.ply` / `.json`,
    hashed over the training settings and the frame count) so a re-run trains from scratch
    only once per scene and training preset."""
    layout = SceneLayout.from_dir(scene)
    tcfg = TrainConfig.preset(train_preset) if isinstance(train_preset, str) else train_preset
    tcfg = tcfg.model_copy(update={"holdout_every": 0})
    presets = dict(update_presets or {"paper": "paper", "ours": "cpu"})
    inf_model = read_colmap_model(layout.inference_model)
    ref_model = read_colmap_model(layout.reference_model)
    inf = _load_views(layout.inference_images, inf_model.cameras, tcfg.max_side)
    gt = load_gt_masks(layout.gt_masks) if layout.gt_masks is not None else {}
    feed = dict(gt) if masks is None else dict(masks)
    held = [i for i in range(len(inf)) if holdout_every > 0 and i % holdout_every == 0]
    train = [i for i in range(len(inf)) if i not in held]
    gt_of = lambda i: resize_mask(gt.get(inf[i][0], np.zeros((1, 1), bool)), inf[i][2].width, inf[i][2].height)  # noqa: E731
    eval_views = [(inf[i][1], inf[i][2], gt_of(i)) for i in held]
    frames = [(inf[i][1], inf[i][2]) for i in train]
    frame_masks = [feed.get(inf[i][0]) for i in train]
    ref_views = _load_views(layout.reference_images, ref_model.cameras, tcfg.max_side)
    ref_cams = [c for _, _, c in ref_views]
    backend = tcfg.backend if tcfg.backend != "torch" else "numba"

    scenes: dict[str, Gaussians] = {"reference": reference}
    seconds = {"reference": 0.0}
    info = {}
    scenes["scratch"], seconds["scratch"] = _scratch(frames, inf_model, tcfg, cache_dir, progress)
    for method, preset in presets.items():
        cfg = UpdateConfig.preset(preset) if isinstance(preset, str) else preset
        cfg = cfg.model_copy(update={"max_side": tcfg.max_side})
        r = update_scene(reference, frames, frame_masks, cfg, reference_cameras=ref_cams, progress=progress)
        scenes[method], seconds[method] = r.gaussians, r.seconds["total"]
        info[method] = {**r.info, "seconds": r.seconds, "removed": len(r.removed_ids), "added": len(r.added_ids),
                        "adapted": len(r.adapted_ids), "reshaped": len(r.reshaped_ids)}

    out: dict = {}
    for method, g in scenes.items():
        out[method] = {**image_scores(g, eval_views, backend, with_lpips), "gaussians": len(g),
                       "seconds": round(seconds[method], 2)}
    unseen_all = unseen_pixels(reference, [c for _, c in frames], ref_cams)
    changes = round_changes(scene)
    unseen = [u & ~changes_hull(cam, changes) for u, cam in zip(unseen_all, ref_cams)]
    rv = [(im, cam) for _, im, cam in ref_views]

    sets = (unseen, unseen_all)
    base = _pooled_psnr(reference, rv, sets, backend)
    after = {m: _pooled_psnr(scenes[m], rv, sets, backend) for m in scenes if m != "reference"}
    for j, key in enumerate(("fading_db", "fading_db_all_unseen")):
        out[key] = {m: None if base[j] is None else round(base[j] - a[j], 3) for m, a in after.items()}
    out.update({"n_train": len(train), "n_heldout": len(held), "n_fading_pixels": int(sum(m.sum() for m in unseen)),
                "n_unseen_pixels": int(sum(m.sum() for m in unseen_all)),
                "masks": "gt" if masks is None else "given", "update": info})
    out["targets"] = update_targets(out)
    if "variant" in out:
        out["targets_variant"] = update_targets(out, "variant")
    return out


def round_changes(scene: str | Path) -> list[dict]:
    """The changes of the scene's inference round (round 1) from its synthetic manifest, with
    their 3D boxes; [] for a scene without one (real captures)."""
    try:
        manifest = load_manifest(scene)
    except InputError:
        return []
    return [c for c in manifest.get("changes", []) if c.get("round", 1) == 1]


def update_targets(scores: Mapping, method: str = "ours") -> dict:
    """The issue's comparisons in one scene's (or the mean's) scores: (d) ours minus (b) scratch
    and (c) paper rules in held-out PSNR, (d) − (b) in LPIPS and in PSNR inside the change masks,
    (b) seconds / (d) seconds, and (d)'s fading (None where a figure is missing). `method`: the
    update scored as (d) ("variant" for the bench's `--variant`)."""
    def diff(other: str, key: str):
        a, b = scores.get(method, {}).get(key), scores.get(other, {}).get(key)
        return None if a is None or b is None else round(a - b, 3)

    ours_s, scratch_s = scores.get(method, {}).get("seconds"), scores.get("scratch", {}).get("seconds")
    return {"psnr_over_scratch": diff("scratch", "psnr"), "psnr_over_paper": diff("paper", "psnr"),
            "lpips_over_scratch": diff("scratch", "lpips"),
            "psnr_changed_over_scratch": diff("scratch", "psnr_changed"),
            "time_ratio": round(scratch_s / ours_s, 2) if ours_s and scratch_s is not None else None,
            "fading_db": scores.get("fading_db", {}).get(method)}


def mean_update_scores(scenes: Mapping[str, dict]) -> dict:
    """{method: {metric: mean over scenes}, "fading_db": {method: mean}, "targets":
    `update_targets` of those means} of per-scene results."""
    methods = [m for m in METHODS if any(m in s for s in scenes.values())]
    mean = {m: {k: _mean(s[m].get(k) for s in scenes.values() if m in s) for k in METRICS} for m in methods}
    for key in ("fading_db", "fading_db_all_unseen"):
        fading_methods = {k for s in scenes.values() for k in s.get(key, {})}
        mean[key] = {m: _mean(s.get(key, {}).get(m) for s in scenes.values()) for m in sorted(fading_methods)}
    mean["targets"] = update_targets(mean)
    if "variant" in mean:
        mean["targets_variant"] = update_targets(mean, "variant")
    return mean


def benchmark_update(scenes: Mapping[str, tuple[str | Path, Gaussians]], **kwargs) -> dict:
    """The protocol over several scenes {name: (scene dir, reference)}: {"scenes", "mean"}."""
    per = {name: benchmark_update_scene(path, ref, **kwargs) for name, (path, ref) in scenes.items()}
    return {"scenes": per, "mean": mean_update_scores(per)}
