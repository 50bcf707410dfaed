"""A/B of render_with_weights: committed copy (oscd_old) vs working tree, dev scene inference poses,
320x240, one thread, alternating. Checks the projection against torch and W_view old vs new."""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # common.py
from common import render_setup
import sys, time
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
sys.path.insert(0, "/work/exp/s21/oldpkg")   # oscd_core at 4b5a4a6, copied and renamed oscd_old
import oscd_old.render.numba_backend as old
from oscd_core.render import numba_backend as new
from oscd_core.render.projection import project, pixel_boxes
scene = Path(sys.argv[1]); reps = int(sys.argv[2])
det, cfg, cams = render_setup(scene)
G = det.gaussians; mw = cfg.fusion.min_weight
T = {"old": [], "new": []}
worst = {"means2d": 0, "conic_rel": 0, "box_flips": 0, "ok_flips": 0, "nnz_diff": 0, "w_maxdiff": 0, "rgb_maxdiff": 0, "identical_views": 0}
for rep in range(reps):
    for ci, cam in enumerate(cams):
        colors = G.colors(torch.as_tensor(cam.center, dtype=G.means.dtype), det._sh_degree)
        if rep == 0:
            with torch.no_grad():
                pr = project(G, cam, 0, colors, 0.01, det._cov3d)
                x0, x1, y0, y1, ok = pixel_boxes(pr, cam.width, cam.height)
            pn, bx = new.project_frozen(G, cam, colors, 0.01, det._cov3d)
            v = pr.valid & pn.valid
            worst["means2d"] = max(worst["means2d"], float((pr.means2d - pn.means2d)[v].abs().max()))
            worst["conic_rel"] = max(worst["conic_rel"], float(((pr.conic - pn.conic).abs() / pr.conic.abs().clamp_min(1e-6))[v].max()))
            okt = ok.numpy()
            worst["ok_flips"] += int((okt != bx[4]).sum())
            both = okt & bx[4]
            worst["box_flips"] += int(sum((b[both] != a.to(torch.int32).numpy()[both]).sum() for a, b in zip((x0, x1, y0, y1), bx[:4])))
        outs = {}
        for name, mod in (("old", old), ("new", new)) if (rep + ci) % 2 == 0 else (("new", new), ("old", old)):
            t0 = time.perf_counter(); outs[name] = mod.render_with_weights(G, cam, colors, mw, t_stop=mw, cov3d=det._cov3d); T[name].append((time.perf_counter() - t0) * 1e3)
        if rep == 0:
            (ra, wa), (rb, wb) = outs["old"], outs["new"]
            worst["rgb_maxdiff"] = max(worst["rgb_maxdiff"], float((ra - rb).abs().max()))
            same = np.array_equal(wa.crow, wb.crow) and np.array_equal(wa.col, wb.col)
            worst["identical_views"] += int(same and np.array_equal(wa.val, wb.val))
            worst["nnz_diff"] = max(worst["nnz_diff"], abs(len(wa.col) - len(wb.col)))
            if same:
                worst["w_maxdiff"] = max(worst["w_maxdiff"], float(np.abs(wa.val - wb.val).max()))
print(scene.name, worst)
print({k: round(float(np.median(v)), 2) for k, v in T.items()}, "per-frame ratio old/new median",
      round(float(np.median(np.array(T["old"]) / np.array(T["new"]))), 3), "n", len(T["old"]))
