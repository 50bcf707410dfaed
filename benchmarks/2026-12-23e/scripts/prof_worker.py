"""Where the worker thread goes (localisation, render) on one dev scene, one thread."""
import os, sys, time
sys.path.insert(0, "/work/main/benchmarks/2026-12-23c/scripts")
from common import scene_setup
from pathlib import Path
import numpy as np, torch
from oscd_core.change.online import OnlineDetector
from oscd_core.change.representation import ChangeView
from oscd_core.render import numba_backend as nb
from oscd_core.eval.detect import inference_camera
from oscd_core.change.scene import SceneLayout

s = scene_setup(Path(sys.argv[1]))
cfg = s["cfg"]
det = OnlineDetector(s["ref"], s["index"], cfg)
layout = SceneLayout.from_dir(Path(sys.argv[1]), use_gt_poses=True)
intr = inference_camera(layout, s["ref"].cameras)
from oscd_core.change.online import frames_from_folder
frames = list(frames_from_folder(layout.inference_images, intr))
det.warm_up(s["poses"][frames[0].name].resized(frames[0].camera.width, frames[0].camera.height))
T = {}
def tic(k, t0): T.setdefault(k, []).append((time.perf_counter() - t0) * 1e3)
g = det.gaussians
mw = cfg.fusion.min_weight
for f in frames:
    t0 = time.perf_counter(); p = det.localise_frame(f); tic("localise (stage)", t0)
    for k in ("descriptors", "retrieval", "pose"):
        T.setdefault("  " + k, []).append(p.timings_ms.get(k, 0))
    cam = p.camera
    t0 = time.perf_counter(); p = det.render_frame(p); tic("render (stage)", t0)
    center = torch.as_tensor(cam.center, dtype=g.means.dtype)
    t0 = time.perf_counter(); colors = g.colors(center, det._sh_degree); tic("  colors", t0)
    t0 = time.perf_counter(); proj, boxes = nb.project_frozen(g, cam, colors, 0.01, det._cov3d); tic("  project_frozen", t0)
    t0 = time.perf_counter(); tiles = nb._Tiles(proj, cam.width, cam.height, boxes); tic("  tiles", t0)
    col = proj.color.float().contiguous().numpy(); dep = proj.depth.float().contiguous().numpy()
    t0 = time.perf_counter(); out = tiles.forward(col, dep, mw, True, mw); tic("  forward+scatter", t0)
    csr = nb.WeightsCSR(*out[-1], cam.height, cam.width, len(g))
    t0 = time.perf_counter(); v = ChangeView.from_csr("", cam, torch.zeros(0), csr); tic("  from_csr (transpose)", t0)
    t0 = time.perf_counter(); v.matrices(); tic("  matrices", t0)
    T.setdefault("  nnz", []).append(len(csr.col))
for k, v in T.items():
    print(f"{k:28s} {np.median(v[2:]):10.2f}")
