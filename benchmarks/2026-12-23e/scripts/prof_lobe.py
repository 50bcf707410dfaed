import sys, time
sys.path.insert(0, "/work/main/benchmarks/2026-12-23c/scripts")
from common import scene_setup
from pathlib import Path
import numpy as np, torch
from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.change.config import ChangeConfig
from oscd_core.change import fusion as F
s = scene_setup(Path(sys.argv[1]))
def tm(f, n=200):
    ts = []
    for _ in range(n):
        t0 = time.perf_counter(); f(); ts.append(time.perf_counter() - t0)
    return round(np.median(ts) * 1e3, 3)
for deg in (0, 1):
    cfg = ChangeConfig.preset("cpu", {"fusion.value_sh_degree": deg})
    det = OnlineDetector(s["ref"], s["index"], cfg)
    list(detect_online(s["ref"], s["index"], s["frames"][:6], cfg, detector=det, poses=s["poses"], progress=False, sequential=True))
    st = det.state; v = st.views[-1]; at = st.lobe_at(v)
    _, g = F.loss_and_grad_sparse(v, st.d, st.config, None, at)
    print(deg, "step", tm(lambda: F.fusion_step(st, len(st.views) - 1)), "loss_grad", tm(lambda: F.loss_and_grad_sparse(v, st.d, st.config, None, at)),
          "adam", tm(lambda: F.adam_update(st, g)), "pre_values", tm(lambda: F.pre_values(st.d, st.config, at)), "mask", tm(lambda: st.mask(len(st.views) - 1), 30))
