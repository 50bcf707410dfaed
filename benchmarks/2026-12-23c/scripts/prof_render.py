"""Where one R_ref render of the online loop goes (dev s11, GT poses, 320x240, one thread)."""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # common.py
from common import render_setup
import time, sys
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from oscd_core.change.representation import ChangeView
from oscd_core.render import numba_backend as nb
from oscd_core.render.projection import project, pixel_boxes
scene = Path(sys.argv[1])
det, cfg, cams = render_setup(scene)
G = det.gaussians
mw = cfg.fusion.min_weight
T = {}
def tic(k, t0):
    T.setdefault(k, []).append((time.perf_counter() - t0) * 1e3)
for rep in range(3):
    for cam in cams:
        t0 = time.perf_counter(); det.render_reference(cam, mw); tic("total render_reference", t0)
        t0 = time.perf_counter()
        center = torch.as_tensor(cam.center, dtype=G.means.dtype); colors = G.colors(center, det._sh_degree); tic("colors", t0)
        t0 = time.perf_counter()
        with torch.no_grad():
            proj = project(G, cam, 0, colors, 0.01, det._cov3d)
        tic("project", t0)
        t0 = time.perf_counter()
        with torch.no_grad():
            x0, x1, y0, y1, ok = pixel_boxes(proj, cam.width, cam.height)
        tic("pixel_boxes", t0)
        t0 = time.perf_counter(); tiles = nb._Tiles(proj, cam.width, cam.height); tic("_Tiles (boxes+sort+bin+geom)", t0)
        t0 = time.perf_counter()
        nb._bin_tiles(np.argsort(proj.depth.numpy(), kind="stable").astype(np.int32)[:0], *tiles.boxes, tiles.tiles_x, -(-cam.height // 16)); tic("(bin empty)", t0)
        col = proj.color.float().contiguous().numpy(); dep = proj.depth.float().contiguous().numpy()
        t0 = time.perf_counter(); out = tiles.forward(col, dep, mw, False, mw); tic("kernel, no weights", t0)
        t0 = time.perf_counter(); out = tiles.forward(col, dep, mw, True, mw); tic("kernel + weights + scatter", t0)
        crow, g, w = out[-1]
        csr = nb.WeightsCSR(crow, g, w, cam.height, cam.width, len(G))
        t0 = time.perf_counter(); tr = csr.transpose(); tic("transpose", t0)
        t0 = time.perf_counter(); v = ChangeView.from_csr("", cam, torch.zeros(0), csr); v.matrices(); tic("from_csr+matrices", t0)
        T.setdefault("nnz", []).append(len(g))
for k, v in T.items():
    print(f"{k:32s} {np.median(v):8.2f}")
