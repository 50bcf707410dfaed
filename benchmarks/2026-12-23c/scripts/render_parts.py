import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # common.py
from common import render_setup
import sys, math
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from oscd_core.render.projection import project, pixel_boxes
from oscd_core.render import numba_backend as nb
scene = Path(sys.argv[1])
det, cfg, cams = render_setup(scene); G = det.gaussians
cam = cams[5]
colors = G.colors(torch.as_tensor(cam.center, dtype=G.means.dtype), det._sh_degree)
with torch.no_grad():
    proj = project(G, cam, 0, colors, 0.01, det._cov3d)
    x0, x1, y0, y1, ok = pixel_boxes(proj, 320, 240)
    box = ((x1 - x0 + 1) * (y1 - y0 + 1))[ok]
    op = proj.opacity[ok]; cov = proj.cov2d[ok]
    det2 = (cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2).clamp_min(0)
    r2 = 2 * torch.log(op.clamp_min(1/255) * 255)
    ell = math.pi * r2 * det2.sqrt()
tiles = nb._Tiles(proj, 320, 240)
out = tiles.forward(proj.color.float().contiguous().numpy(), proj.depth.float().contiguous().numpy(), 3e-3, True, 3e-3)
print("gaussians in view", int(ok.sum()), "of", len(G), "tile-list entries", len(tiles.lists))
print("sum box px", float(box.sum()), "sum ellipse px (alpha>=1/255, clipped not)", float(ell.sum()))
print("n_pairs composited", out[6], "kept weights", len(out[7][1]), "pixels", 320 * 240)
print("opacity quantiles", np.quantile(op.numpy(), [0.1, 0.5, 0.9]).round(3))
import time
W, H = 320, 240
col = proj.color.float().contiguous().numpy(); dep = proj.depth.float().contiguous().numpy()
res = {"alloc": [], "_forward": [], "_forward_noweights": [], "cumsum+alloc": [], "_scatter": []}
for rep in range(15):
    t0 = time.perf_counter()
    P, C, N = W * H, 3, len(col)
    out_color = np.zeros((P, C)); out_alpha = np.zeros(P); out_depth = np.zeros(P); counts = np.zeros(P, np.int64)
    t_final = np.ones(P); last = np.full(P, -1, np.int64); visible = np.zeros(N, np.bool_)
    n_buf = int(tiles.cap[-1]); buf_g, buf_w, buf_li = np.empty(n_buf, np.int32), np.empty(n_buf, np.float32), np.empty(n_buf, np.uint8)
    used = np.zeros(len(tiles.cap) - 1, np.int64)
    res["alloc"].append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    nb._forward(*tiles.args(), col, dep, W, H, tiles.tiles_x, 3e-3, out_color, out_alpha, out_depth, counts, t_final, last, visible, True, tiles.cap, buf_g, buf_w, buf_li, used, 3e-3)
    res["_forward"].append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    crow = np.zeros(P + 1, np.int64); np.cumsum(counts, out=crow[1:]); out_g = np.empty(int(crow[-1]), np.int32); out_w = np.empty(int(crow[-1]), np.float32)
    res["cumsum+alloc"].append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    nb._scatter(tiles.cap, used, buf_g, buf_w, buf_li, crow, W, tiles.tiles_x, out_g, out_w)
    res["_scatter"].append(time.perf_counter() - t0)
    out_color[:] = 0; out_alpha[:] = 0; out_depth[:] = 0; counts[:] = 0; t_final[:] = 1; last[:] = -1
    t0 = time.perf_counter()
    nb._forward(*tiles.args(), col, dep, W, H, tiles.tiles_x, 3e-3, out_color, out_alpha, out_depth, counts, t_final, last, visible, False, tiles.cap, buf_g, buf_w, buf_li, used, 3e-3)
    res["_forward_noweights"].append(time.perf_counter() - t0)
print({k: round(float(np.median(v)) * 1e3, 2) for k, v in res.items()})
res = {k: [] for k in ("colors", "project", "pixel_boxes", "depth argsort", "_bin_tiles", "_Tiles total", "cov3d once")}
for rep in range(15):
    t0 = time.perf_counter(); colors = G.colors(torch.as_tensor(cam.center, dtype=G.means.dtype), det._sh_degree); res["colors"].append(time.perf_counter() - t0)
    with torch.no_grad():
        t0 = time.perf_counter(); proj = project(G, cam, 0, colors, 0.01, det._cov3d); res["project"].append(time.perf_counter() - t0)
        t0 = time.perf_counter(); x0, x1, y0, y1, ok = pixel_boxes(proj, 320, 240); res["pixel_boxes"].append(time.perf_counter() - t0)
    t0 = time.perf_counter(); idx = torch.nonzero(ok).squeeze(1).numpy(); d = proj.depth.numpy()[idx]; order = idx[np.argsort(d, kind="stable")].astype(np.int32); res["depth argsort"].append(time.perf_counter() - t0)
    t0 = time.perf_counter(); nb._bin_tiles(order, *tiles.boxes, tiles.tiles_x, 15); res["_bin_tiles"].append(time.perf_counter() - t0)
    t0 = time.perf_counter(); nb._Tiles(proj, 320, 240); res["_Tiles total"].append(time.perf_counter() - t0)
print("sh_degree", det._sh_degree, {k: round(float(np.median(v)) * 1e3, 2) for k, v in res.items() if v})
