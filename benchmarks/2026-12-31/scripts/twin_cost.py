"""The numba render of R_ref at dev s11's 25 inference poses (320×240, min_weight 1e-3, one thread):
its serial twins against the parallel kernels launched with one thread, interleaved, 5 rounds; and
the arrays compared. usage: twin_cost.py SCENE OUT.json"""
import json, statistics, sys, time
from pathlib import Path
sys.path.insert(0, "/work/main/benchmarks/2026-12-23c/scripts")
import numpy as np, torch
torch.set_num_threads(1)
from common import render_setup
import oscd_core.render.numba_backend as nb

det, cfg, cams = render_setup(Path(sys.argv[1]))
serial = nb._SERIAL

def parallel_launch(kernel, *args):
    return kernel(*args)

def serial_launch(kernel, *args):
    return serial[kernel](*args)

times = {"serial twins": [], "parallel kernels, 1 thread": []}
same = True
for r in range(5):
    for name, launch in (("serial twins", serial_launch), ("parallel kernels, 1 thread", parallel_launch)):
        nb._launch = launch
        out = []
        for cam in cams:
            t0 = time.perf_counter()
            rgb, view = det.render_reference(cam, cfg.fusion.min_weight)
            view.matrices()
            times[name].append((time.perf_counter() - t0) * 1e3)
            out.append((rgb, view.val.copy() if hasattr(view.val, "copy") else view.val.clone()))
        if r == 0:
            if name == "serial twins":
                ref = out
            else:
                same &= all(np.array_equal(a[0], b[0]) and np.array_equal(np.asarray(a[1]), np.asarray(b[1])) for a, b in zip(ref, out))
med = {k: statistics.median(v) for k, v in times.items()}
print(f"| render + W/Wᵀ, {Path(sys.argv[1]).name}, 25 poses × 5 | ms (median) |")
print("|---|---|")
for k, v in med.items():
    print(f"| {k} | {v:.1f} |")
print("same arrays:", same)
Path(sys.argv[2]).write_text(json.dumps({"median_ms": med, "same_arrays": bool(same), "renders": len(times["serial twins"])}, indent=1))
