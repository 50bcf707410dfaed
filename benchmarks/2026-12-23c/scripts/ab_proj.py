"""project + pixel_boxes (torch) against project_frozen (numba), dev s11 inference poses, one thread, alternating."""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # common.py
from common import render_setup
import sys, time
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from oscd_core.render.numba_backend import project_frozen, _Tiles
from oscd_core.render.projection import project
scene = Path(sys.argv[1])
det, cfg, cams = render_setup(scene)
G = det.gaussians
T = {"torch project + _Tiles": [], "project_frozen + _Tiles": []}
for rep in range(4):
    for cam in cams:
        colors = G.colors(torch.as_tensor(cam.center, dtype=G.means.dtype), det._sh_degree)
        for k in (list(T) if rep % 2 == 0 else list(T)[::-1]):
            t0 = time.perf_counter()
            with torch.no_grad():
                if k.startswith("torch"):
                    p = project(G, cam, 0, colors, 0.01, det._cov3d); _Tiles(p, 320, 240)
                else:
                    p, b = project_frozen(G, cam, colors, 0.01, det._cov3d); _Tiles(p, 320, 240, b)
            T[k].append((time.perf_counter() - t0) * 1e3)
print({k: round(float(np.median(v)), 2) for k, v in T.items()})
