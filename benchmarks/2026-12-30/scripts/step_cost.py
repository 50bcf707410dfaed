"""The fusion step's cost without `fusion.decay_views` (0), with it at 25 (on, but every factor 1 in this
25-view round) and at 12 (factors below 1 where more than 12 views see a Gaussian), interleaved on one
online round's state (dev s15, GT poses, the cpu preset's online round), medians of R repeats of 50 steps.
usage: step_cost.py OUT.json [R]"""
import json, os, sys, time
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from common import online_round, scene_setup
from oscd_core.change.config import ChangeConfig
from oscd_core.change.fusion import fusion_step

out, reps = Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 30
su = scene_setup(Path.home() / ".cache/oscd/synthetic/bench_outdoor_360_s15")
det, _ = online_round(su)
base = det.state
states = {}
for k in (0, 25, 12):
    st = base.fork()
    st.config = st.config.model_copy(update={"decay_views": k, "decay_power": 1.0})
    states[k] = st
times = {k: [] for k in states}
for r in range(reps):
    for k, st in states.items():
        t0 = time.perf_counter()
        for s in range(50):
            fusion_step(st, s % len(st.views))
        times[k].append((time.perf_counter() - t0) / 50 * 1e3)
row = {f"decay_views={k}": float(np.median(v)) for k, v in times.items()}
row["ratio_25"] = row["decay_views=25"] / row["decay_views=0"]
row["ratio_12"] = row["decay_views=12"] / row["decay_views=0"]
row["what"] = "ms per fusion step (medians of %d repeats of 50 steps, interleaved), dev s15's 25 views" % reps
print(row)
out.write_text(json.dumps(row, indent=1))
