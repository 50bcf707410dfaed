"""Refinement and the direction lobe (GT poses, cpu preset): per scene one online round, then on forks:
the default refinement; refinement with the lobe frozen (only the constant term moves); the default
refinement's masks read with the constant term alone; and online ∪ refined."""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import scene_setup
from pathlib import Path
import numpy as np, torch
from oscd_core.change.fusion import optimise
from oscd_core.change.online import OnlineDetector, detect_online

out = Path(sys.argv[1]); rows = json.loads(out.read_text()) if out.exists() else {}
def f1_mean(masks, gt):
    f = []
    for k, m in masks.items():
        g = gt[k]; tp, fp, fn = (m & g).sum(), (m & ~g).sum(), (~m & g).sum()
        f.append(2 * tp / max(1, 2 * tp + fp + fn))
    return float(np.mean(f))
for scene in map(Path, sys.argv[2:]):
    if scene.name in rows: continue
    su = scene_setup(scene)
    det = OnlineDetector(su["ref"], su["index"], su["cfg"])
    on = {r.name: r.mask for r in detect_online(su["ref"], su["index"], su["frames"], su["cfg"], detector=det,
                                                poses=su["poses"], progress=False, sequential=True)}
    gt = su["gt"]; st0 = det.state
    n = st0.config.refinement_steps(len(st0.views))
    a = st0.fork(); optimise(a, n); ref = a.masks()
    b = st0.fork(); lobe = b.d[:, 1:].clone(); m1 = b.exp_avg[:, 1:].clone(); m2 = b.exp_avg_sq[:, 1:].clone()
    for _ in range(n):
        optimise(b, 1)
        b.d[:, 1:] = lobe; b.exp_avg[:, 1:] = m1; b.exp_avg_sq[:, 1:] = m2
    frozen = b.masks()
    c = a.fork(); c.d[:, 1:] = 0; const = c.masks()
    row = {"online": f1_mean(on, gt), "refined": f1_mean(ref, gt), "frozen_lobe": f1_mean(frozen, gt),
           "refined_constant_only": f1_mean(const, gt), "union": f1_mean({k: on[k] | ref[k] for k in on}, gt),
           "union_frozen": f1_mean({k: on[k] | frozen[k] for k in on}, gt), "steps": n}
    rows[scene.name] = row
    print(scene.name, " ".join(f"{k} {v:.4f}" for k, v in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
