"""One fusion step, torch (`loss_and_grad_sparse` + `adam_update`) against compiled (`step.fused_step`),
and the masks' edge snap, torch against compiled, on a dev scene's round (6 frames, GT poses, the `cpu`
preset, with and without the direction lobe), one torch thread: median ms of 200 steps (30 masks), and
the largest |Δd| after 40 steps of each from one state. Usage: ab_step.py SCENE_DIR OUT.json"""
import json, sys, time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "2026-12-23c" / "scripts"))
import numpy as np
import torch

from common import scene_setup
from oscd_core.change import fusion as F
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.change.step import fused_step

torch.set_num_threads(1)
s = scene_setup(Path(sys.argv[1]))


def tm(f, n=200):
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3)


def torch_step(st, v):
    loss, g = F.loss_and_grad_sparse(v, st.d, st.config, None, st.lobe_at(v))
    F.adam_update(st, g)
    return loss


rows = {}
for deg in (0, 1):
    cfg = ChangeConfig.preset("cpu", {"fusion.value_sh_degree": deg})
    det = OnlineDetector(s["ref"], s["index"], cfg)
    list(detect_online(s["ref"], s["index"], s["frames"][:6], cfg, detector=det, poses=s["poses"], progress=False,
                       sequential=True))
    st = det.state
    a, b = st.fork(), st.fork()
    for k in range(40):
        v = st.views[k % len(st.views)]
        torch_step(a, v)
        fused_step(b, v)
    row = {"max_abs_dd_40_steps": float((a.d - b.d).abs().max()), "max_abs_d": float(a.d.abs().max())}
    v, i = st.views[-1], len(st.views) - 1
    a, b = st.fork(), st.fork()
    row.update(torch_step_ms=tm(lambda: torch_step(a, v)), compiled_step_ms=tm(lambda: fused_step(b, v)))
    for compiled in (False, True):
        st.config.compiled = compiled
        row[f"mask_ms_{'compiled' if compiled else 'torch'}"] = tm(lambda: st.mask(i), 30)
    rows[f"value_sh_degree={deg}"] = row
print(f"{'':18} {'torch step':>11} {'compiled':>9} {'ratio':>6} {'mask torch':>11} {'compiled':>9} {'|Δd| 40':>9}")
for k, r in rows.items():
    print(f"{k:18} {r['torch_step_ms']:11.2f} {r['compiled_step_ms']:9.2f} {r['torch_step_ms'] / r['compiled_step_ms']:6.2f} "
          f"{r['mask_ms_torch']:11.2f} {r['mask_ms_compiled']:9.2f} {r['max_abs_dd_40_steps']:9.1e}")
Path(sys.argv[2]).write_text(json.dumps({"scene": Path(sys.argv[1]).name, "rows": rows}, indent=1))
