"""A/B of the forward kernel: oscd_core.render.numba_backend vs oscd_core.render._nbx (scratch copy)."""
import sys, time
sys.path.insert(0, "/work/main/benchmarks/2026-12-23c/scripts")
from common import render_setup
from pathlib import Path
import numpy as np, torch
from oscd_core.render import numba_backend as nb
from oscd_core.render import _nbx as nx
det, cfg, cams = render_setup(Path(sys.argv[1]))
g = det.gaussians; mw = cfg.fusion.min_weight
T = {}
def tic(k, t0): T.setdefault(k, []).append((time.perf_counter() - t0) * 1e3)
same = True
for rep in range(2):
  for cam in cams:
    colors = g.colors(torch.as_tensor(cam.center, dtype=g.means.dtype), det._sh_degree)
    r = {}
    for name, mod in (("old", nx), ("new", nb)):
        t0 = time.perf_counter()
        rgb, csr = mod.render_with_weights(g, cam, colors, mw, t_stop=mw, cov3d=det._cov3d)
        csr.transpose()
        tic(name, t0)
        r[name] = (rgb, csr)
    a, b = r["old"], r["new"]
    ta, tb = a[1].transpose(), b[1].transpose()
    eq = all(np.array_equal(x, y) for x, y in zip(ta, tb)) and torch.equal(a[0], b[0]) and all(np.array_equal(x, y) for x, y in ((a[1].crow, b[1].crow), (a[1].col, b[1].col), (a[1].val, b[1].val)))
    if not eq:
        d = (a[0]-b[0]).abs().max().item()
        print("differ", d, len(a[1].col), len(b[1].col)); same = False
print({k: round(float(np.median(v)), 2) for k, v in T.items()}, "ratio", np.median(np.array(T["old"]) / np.array(T["new"])), "same", same)
