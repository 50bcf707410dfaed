"""usage: refine_one_value.py OUT.json SCENE… (GT poses; written at 6cdb38f, before fusion.refine_lobe: the
default refinement there kept the lobe). Refinement with the lobe zeroed and frozen (one value per Gaussian from the online state's constant term)."""
import sys, json
import os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup
from pathlib import Path
from oscd_core.change.fusion import optimise
from oscd_core.eval.detect import scores
out = Path(sys.argv[1]); rows = json.loads(out.read_text()) if out.exists() else {}
for scene in map(Path, sys.argv[2:]):
    if scene.name in rows: continue
    su = scene_setup(scene); det, on = online_round(su); gt = su["gt"]; st0 = det.state
    n = st0.config.refinement_steps(len(st0.views))
    a = st0.fork(); optimise(a, n); ref = a.refined_masks()
    b = st0.fork(); b.d[:, 1:] = 0; b.exp_avg[:, 1:] = 0; b.exp_avg_sq[:, 1:] = 0
    for _ in range(n):
        optimise(b, 1); b.d[:, 1:] = 0; b.exp_avg[:, 1:] = 0; b.exp_avg_sq[:, 1:] = 0
    z = b.refined_masks()
    row = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"], "refined_lobe_zeroed": scores(z, gt)["f1"], "steps": n}
    rows[scene.name] = row
    print(scene.name, " ".join(f"{k} {v:.4f}" for k, v in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
