"""Per-frame wall, process CPU and spill-write time over a long round (diagnosis of the FPS ratio)."""
import json, sys, time, os
from pathlib import Path
import numpy as np
import torch
torch.set_num_threads(1)
from oscd_core.change import OnlineDetector, SceneLayout, frames_from_folder, inference_camera
from oscd_core.change.config import ChangeConfig
from oscd_core.change import spill
from oscd_core.eval.detect import train_config, long_site
from oscd_core.recon.reference import build_reference

scene = Path(sys.argv[1]); n = int(sys.argv[2]); out = Path(sys.argv[3])
over = [a for a in sys.argv[4:]]
from oscd_core.config import parse_assignments
cfg = ChangeConfig.preset("cpu", parse_assignments(over))
cache = Path("/work/cache/bench_update")
lay = SceneLayout.from_dir(scene, use_gt_poses=True)
ref, index = build_reference(lay.reference_images, cache / scene.name, lay.reference_model, train=train_config("cpu"), pose=cfg.pose)
lp = long_site(scene, n, cache)
lay = SceneLayout.from_dir(lp, use_gt_poses=True)
intr = inference_camera(lay, ref.cameras)
wr = []
orig = spill.ViewCache._write_file      # the writer (the spill thread since a538c3a; before, the fusion's thread)
def timed(*a):
    t = time.perf_counter(); out = orig(*a); wr.append((len(rows), time.perf_counter() - t)); return out
spill.ViewCache._write_file = staticmethod(timed)
det = OnlineDetector(ref, index, cfg)
cam0 = next(iter(ref.cameras.values()))
det.warm_up(cam0.resized(intr.width, intr.height) if not isinstance(intr, dict) else cam0)
rows = []
t0 = time.perf_counter(); c0 = time.process_time()
for r in det.stream(frames_from_folder(lay.inference_images, intr)):
    t1 = time.perf_counter(); c1 = time.process_time()
    rows.append({"wall": t1 - t0, "cpu": c1 - c0, "t": r.timings_ms})
    t0, c0 = t1, c1
w = np.zeros(len(rows))
for i, s in wr:
    w[min(i, len(rows) - 1)] += s
res = []
for b in range(0, len(rows), 100):
    blk = rows[b:b + 100]
    d = {"block": b, "fps": len(blk) / sum(x["wall"] for x in blk), "cpu_ms": 1e3 * np.median([x["cpu"] for x in blk]),
         "write_ms": 1e3 * float(np.mean(w[b:b + 100]))}
    for k in blk[0]["t"]:
        d[k] = float(np.median([x["t"].get(k, 0) for x in blk]))
    res.append(d)
    print(" ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in d.items()), flush=True)
out.write_text(json.dumps({"overrides": over, "blocks": res, "stats": det.state.cache.stats}, indent=1))
