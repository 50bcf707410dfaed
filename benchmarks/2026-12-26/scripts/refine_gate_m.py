"""usage: refine_gate_m.py OUT.json SCENE… (GT poses, at 6cdb38f). Refined additions gated by the refined fused map m: online ∪ (refined ∧ m_ref > t)."""
import sys, json
import os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import refined_round
from pathlib import Path
import numpy as np
from oscd_core.eval.detect import scores
rows = {}
for scene in map(Path, sys.argv[2:]):
    rr = refined_round(scene)
    on, ref, gt, m_on, m_ref = rr["online"], rr["refined"], rr["gt"], rr["m_online"], rr["m_refined"]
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
