"""Fading of the colour least squares alone on one dev scene, for fit settings: colorfit_fading.py SCENE."""
import sys, time
from pathlib import Path
import numpy as np, torch
import bench_split
import oscd_core.eval.update as EU
from oscd_core.eval.campaign import changes_hull
from oscd_core.recon.train import resize_view
from oscd_core.update import UpdateConfig
from oscd_core.update.appearance import fit_colors
from oscd_core.update.masks import resize_mask, update_masks
from oscd_core.update.unseen import unseen_pixels
from oscd_core.metrics import psnr

torch.set_num_threads(1)
name = sys.argv[1]
scene, ref, tcfg, inf, gt, ref_views = bench_split.load(name)
train = [i for i in range(len(inf)) if i % 5 != 0]
held = [i for i in range(len(inf)) if i % 5 == 0]
cfg = UpdateConfig.preset("cpu")
images, cams, keep = [], [], []
for i in train:
    im, cam = resize_view(np.asarray(inf[i][1], np.float32), inf[i][2], cfg.max_side)
    m = gt.get(inf[i][0]); m = np.zeros((cam.height, cam.width), bool) if m is None else resize_mask(m, cam.width, cam.height)
    d, _ = update_masks(m, cfg.dilate_px, cfg.erode_px, cfg.kernel_side)
    images.append(im); cams.append(cam); keep.append(~d)
ref_cams = [c for _, _, c in ref_views]
unseen_all = unseen_pixels(ref, cams, ref_cams)
unseen = [u & ~changes_hull(cam, EU.round_changes(scene)) for u, cam in zip(unseen_all, ref_cams)]
rv = [(im, cam) for _, im, cam in ref_views]
base = EU._pooled_psnr(ref, rv, [unseen], "numba")[0]
hv = [(inf[i][1], inf[i][2], resize_mask(gt.get(inf[i][0], np.zeros((1, 1), bool)), inf[i][2].width, inf[i][2].height)) for i in held]
print("pixels", int(sum(u.sum() for u in unseen)), "base held-out", round(EU.image_scores(ref, hv, "numba", False)["psnr_unchanged"], 3))
anc = list(zip(ref_cams, unseen_all))
for label, kw in [("default (prior 0.3)", {}), ("prior 3", {"prior": 3.0}),
                  ("anchors 1", {"anchors": anc, "anchor_weight": 1.0}), ("anchors 10", {"anchors": anc, "anchor_weight": 10.0}),
                  ("anchors 100", {"anchors": anc, "anchor_weight": 100.0})]:
    t = time.time()
    f = fit_colors(ref, torch.ones(len(ref), dtype=torch.bool), images, cams, keep, **{"prior": cfg.color_fit_prior, "iterations": cfg.color_fit_iterations, **kw})
    fad = base - EU._pooled_psnr(f.gaussians, rv, [unseen], "numba")[0]
    out = EU.image_scores(f.gaussians, hv, "numba", False)["psnr_unchanged"]
    moved = int((f.delta.abs().max(1).values > 1e-3).sum())
    print(f"{label:<28} fading {fad:.3f} dB  held-out outside masks {out:.3f}  moved {moved}  {time.time()-t:.0f}s", flush=True)
