"""Pixels refinement adds (refined ∧ ¬online) and removes, by the frame's own cue C/2: TP/FP per bin; and
rules: refined components that touch the online mask only; additions only above a cue level."""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup
from pathlib import Path
import numpy as np, cv2
from oscd_core.change.fusion import optimise
from oscd_core.eval.detect import scores

out = Path(sys.argv[1]); rows = {}
bins = [0.0, 0.333, 0.4, 0.45, 0.5, 0.55, 0.6, 0.667, 2.0]
def touching(ref, on):
    n, lab = cv2.connectedComponents(ref.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool); keep[np.unique(lab[on & ref])] = True; keep[0] = False
    return keep[lab]
for scene in map(Path, sys.argv[2:]):
    su = scene_setup(scene)
    det, on = online_round(su)
    optimise(det.state, det.state.config.refinement_steps(len(det.state.views)))   # the refined state alone
    ref = det.state.masks()
    gt = su["gt"]
    cue = {v.name: 0.5 * v.cue.reshape(v.height, v.width).numpy() for v in det.state.views}
    add = np.zeros((len(bins) - 1, 2), int); rem = np.zeros((len(bins) - 1, 2), int)
    for k in on:
        a = ref[k] & ~on[k]; r = on[k] & ~ref[k]; g = gt[k]
        ia = np.digitize(cue[k][a], bins) - 1; ir = np.digitize(cue[k][r], bins) - 1
        np.add.at(add, (ia, g[a].astype(int)), 1); np.add.at(rem, (ir, g[r].astype(int)), 1)
    rules = {"online": on, "refined": ref, "or": {k: on[k] | ref[k] for k in on},
             "touching": {k: touching(ref[k], on[k]) for k in on},
             "or_touching": {k: on[k] | touching(ref[k], on[k]) for k in on}}
    for t in (0.45, 0.5, 0.55, 0.6):
        rules[f"add_above_{t}"] = {k: (ref[k] & (on[k] | (cue[k] > t))) for k in on}
        rules[f"or_add_above_{t}"] = {k: on[k] | (ref[k] & (cue[k] > t)) for k in on}
    row = {"added_fp_tp_by_cue": add.tolist(), "removed_fp_tp_by_cue": rem.tolist(), "bins": bins,
           "f1": {k: scores(v, gt)["f1"] for k, v in rules.items()}}
    rows[scene.name] = row
    print(scene.name, "added [fp,tp] by C/2 bin", add.tolist(), "removed", rem.tolist(), flush=True)
    print("  ", " ".join(f"{k} {v:.4f}" for k, v in row["f1"].items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
