"""Refinement and the direction lobe (GT poses, cpu preset): per scene one online round, then on forks:
the default refinement; refinement with the lobe frozen (only the constant term moves); the default
refinement's masks read with the constant term alone; and online ∪ refined."""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup
from pathlib import Path
from oscd_core.change.fusion import optimise
from oscd_core.eval.detect import scores

out = Path(sys.argv[1]); rows = json.loads(out.read_text()) if out.exists() else {}
for scene in map(Path, sys.argv[2:]):
    if scene.name in rows: continue
    su = scene_setup(scene)
    det, on = online_round(su)
    gt = su["gt"]; st0 = det.state
    n = st0.config.refinement_steps(len(st0.views))
    a = st0.fork(); optimise(a, n); ref = a.masks()
    b = st0.fork(); lobe = b.d[:, 1:].clone(); m1 = b.exp_avg[:, 1:].clone(); m2 = b.exp_avg_sq[:, 1:].clone()
    for _ in range(n):
        optimise(b, 1)
        b.d[:, 1:] = lobe; b.exp_avg[:, 1:] = m1; b.exp_avg_sq[:, 1:] = m2
    frozen = b.masks()
    c = a.fork(); c.d[:, 1:] = 0; const = c.masks()
    row = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"], "frozen_lobe": scores(frozen, gt)["f1"],
           "refined_constant_only": scores(const, gt)["f1"], "union": scores({k: on[k] | ref[k] for k in on}, gt)["f1"],
           "union_frozen": scores({k: on[k] | frozen[k] for k in on}, gt)["f1"], "steps": n}
    rows[scene.name] = row
    print(scene.name, " ".join(f"{k} {v:.4f}" for k, v in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
