"""usage: refine_gate_m.py OUT.json SCENE… (GT poses, at 6cdb38f). Refined additions gated by the refined fused map m: online ∪ (refined ∧ m_ref > t)."""
import sys, json
import os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup
from pathlib import Path
import numpy as np
from oscd_core.change.online import refine
from oscd_core.eval.detect import scores
rows = {}
for scene in map(Path, sys.argv[2:]):
    su = scene_setup(scene); det, on = online_round(su)
    st = det.state
    m_on = {v.name: st.change_map(i).numpy() for i, v in enumerate(st.views)}
    ref = refine(st, progress=None); gt = su["gt"]
    m_ref = {v.name: st.change_map(i).numpy() for i, v in enumerate(st.views)}
    r = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"]}
    for t in (0.5, 0.6, 0.7, 0.8, 0.9):
        r[f"m>{t}"] = scores({k: on[k] | (ref[k] & (m_ref[k] > t)) for k in on}, gt)["f1"]
    for d in (0.0, 0.1, 0.2):
        r[f"m_up>{d}"] = scores({k: on[k] | (ref[k] & (m_ref[k] > m_on[k] + d)) for k in on}, gt)["f1"]
    add = {k: ref[k] & ~on[k] for k in on}
    r["added_m_ref_fp_tp"] = [float(np.mean(np.concatenate([m_ref[k][add[k] & ~gt[k]] for k in on]) if any((add[k] & ~gt[k]).any() for k in on) else [0])),
                              float(np.mean(np.concatenate([m_ref[k][add[k] & gt[k]] for k in on]) if any((add[k] & gt[k]).any() for k in on) else [0]))]
    rows[scene.name] = r
    print(scene.name, " ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items()), flush=True)
    Path(sys.argv[1]).write_text(json.dumps(rows, indent=1))
