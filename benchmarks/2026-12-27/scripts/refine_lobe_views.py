"""Refinement that keeps the direction lobe only for some Gaussians, the others' lobe held at 0 (GT poses,
the cpu preset; one online round per scene, then forks of its state): 'lobe' (every Gaussian), 'one'
(none: the default's drop_lobe), 'n>=K' (Gaussians that at least K views see: env COUNTS=K,…), 'R<r'
(Gaussians whose mean unit direction to the cameras that see them is shorter than r: env SPREADS=r,…).
Env FRAMES=N: the first N frames only; STEPS_PER_VIEW: the refinement budget (default the preset's).
usage: refine_lobe_views.py OUT.json SCENE…"""
import os
import sys, json, time
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup
from pathlib import Path
import numpy as np, torch
import oscd_core.change.fusion as F
from oscd_core.change.lobe import directions
from oscd_core.eval.detect import scores
out = Path(sys.argv[1]); rows = json.loads(out.read_text()) if out.exists() else {}
HOLD = {"rows": None}
orig = F.fused_step
def held(state, view):
    loss = orig(state, view)
    if HOLD["rows"] is not None and state.d.dim() == 2:
        state.d[HOLD["rows"], 1:] = 0.0
    return loss
F.fused_step = held
def spread(st):
    n = len(st.geometry); s = torch.zeros(n, 3); cnt = torch.zeros(n)
    for v in st.views:
        _, WT = v.matrices()
        seen = torch.mv(WT, torch.ones(v.n_pixels)) >= 1.0
        s[seen] += directions(st.geometry.means[seen], v.camera.center)
        cnt[seen] += 1
    return s.norm(dim=1) / cnt.clamp_min(1), cnt
for scene in map(Path, sys.argv[2:]):
    key = scene.name + (f"_first{os.environ['FRAMES']}" if os.environ.get("FRAMES") else "") + \
        (f"_spv{os.environ['STEPS_PER_VIEW']}" if os.environ.get("STEPS_PER_VIEW") else "")
    if key in rows: continue
    su = scene_setup(scene)
    nf = int(os.environ.get("FRAMES", "0"))
    if nf:
        su["frames"] = su["frames"][:nf]
        names_ = {f.name for f in su["frames"]}
        su["gt"] = {k: v for k, v in su["gt"].items() if k in names_}
    det, on = online_round(su); st = det.state; gt = su["gt"]
    R, cnt = spread(st)
    n = int(os.environ.get("STEPS_PER_VIEW", st.config.refine_steps_per_view)) * len(st.views)
    r = {"online": scores(on, gt)["f1"], "views": len(st.views),
         "R_quantiles": [float(q) for q in torch.quantile(R[cnt > 0], torch.tensor([0.1, 0.5, 0.9]))]}
    variants = ([("lobe", None), ("one", 0.0)] if not os.environ.get("NO_BASE") else []) + [(f"n>={k}", -float(k)) for k in os.environ.get("COUNTS", "").split(",") if k]
    variants += [(f"R<{x}", float(x)) for x in os.environ.get("SPREADS", "0.98,0.95,0.9").split(",") if x]
    r["count_quantiles"] = [float(q) for q in torch.quantile(cnt[cnt > 0], torch.tensor([0.1, 0.5, 0.9]))]
    for name, r0 in variants:
        f = st.fork(); t0 = time.time()
        if r0 == 0.0:
            f.drop_lobe(); HOLD["rows"] = None
        elif r0 is None:
            HOLD["rows"] = None
        else:
            off = (cnt < -r0) if r0 < 0 else ((R >= r0) | (cnt < 3))
            rows_ = torch.nonzero(off).squeeze(1)
            f.d[rows_, 1:] = 0.0; HOLD["rows"] = rows_
            r[f"share_lobe_{name}"] = float(1 - len(rows_) / len(R))
        F.optimise(f, n, progress=None); HOLD["rows"] = None
        r[name] = scores(f.refined_masks(), gt)["f1"]; r[f"s_{name}"] = round(time.time() - t0, 1)
    rows[key] = r
    print(key, json.dumps(r), flush=True)
    out.write_text(json.dumps(rows, indent=1))
