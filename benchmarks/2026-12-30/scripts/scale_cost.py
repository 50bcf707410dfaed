"""What the decay adds to a frame's commit: `view_support` of one new view plus `step_scale`, on dev s15's
online state (GT poses), median of 30. usage: scale_cost.py"""
import sys, time
import os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np, torch
from common import online_round, scene_setup
su = scene_setup(Path.home() / ".cache/oscd/synthetic/bench_outdoor_360_s15")
det, _ = online_round(su)
st = det.state
ts = []
for r in range(30):
    st.support_upto = len(st.views) - 1   # count the last view again (the support grows: only the time matters)
    st.__dict__.pop("_step_scale", None)
    t0 = time.perf_counter(); st.view_support(); st.step_scale(); ts.append((time.perf_counter() - t0) * 1e3)
print("view_support (one view) + step_scale ms, median", np.median(ts))
