"""compute_cues at 320×240 (XFeat cue, cpu preset) with and without the colour cue, interleaved,
one thread: median ms of N calls each. usage: cue_cost.py [N]"""
import sys, time
import numpy as np
import torch
from oscd_core.change.config import ChangeConfig
from oscd_core.change.cues import compute_cues, get_dense_features
from oscd_core.synthetic.textures import make_texture

torch.set_num_threads(1)
n = int(sys.argv[1]) if len(sys.argv) > 1 else 30
rng = np.random.default_rng(0)
render = np.ascontiguousarray(make_texture("stones", 320, rng)[:240, :320], dtype=np.float32)
frame = render.copy()
frame[80:160, 190:290] *= np.array([0.8, 1.4, 0.6], np.float32)
on = ChangeConfig.preset("cpu").cues
off = on.model_copy(update={"colour_floor": 0.0})
ext = get_dense_features(on)
times = {"with": [], "without": []}
for _ in range(3):
    compute_cues(frame, render, on, ext)
for _ in range(n):
    for name, cfg in (("with", on), ("without", off)):
        t = time.perf_counter()
        compute_cues(frame, render, cfg, ext)
        times[name].append(1e3 * (time.perf_counter() - t))
w, wo = np.median(times["with"]), np.median(times["without"])
print(f"compute_cues 320×240, median of {n}: with the colour cue {w:.1f} ms, without {wo:.1f} ms, ratio {w / wo:.3f}")
