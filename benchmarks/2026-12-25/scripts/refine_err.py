"""Online vs refined masks per scene (GT poses, cpu preset): TP/FP/FN, and combinations of the two masks
(refined ∧ dilate(online), online ∨ refined, online ∧ refined, refined ∧ online-support)."""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup
from pathlib import Path
import numpy as np, cv2
from oscd_core.change.fusion import optimise
from oscd_core.eval.detect import scores

out = Path(sys.argv[1]); rows = {}
def counts(masks, gt):
    tp = fp = fn = 0
    for k, m in masks.items():
        g = gt[k]; tp += int((m & g).sum()); fp += int((m & ~g).sum()); fn += int((~m & g).sum())
    return {"tp": tp, "fp": fp, "fn": fn, "f1": 2 * tp / max(1, 2 * tp + fp + fn)}
for scene in map(Path, sys.argv[2:]):
    su = scene_setup(scene)
    det, on = online_round(su)
    b0 = det.state.masks()
    optimise(det.state, det.state.config.refinement_steps(len(det.state.views)))   # the refined state alone
    ref = det.state.masks()
    gt = su["gt"]
    def dil(m, r):
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        return cv2.dilate(m.astype(np.uint8), k).astype(bool)
    combos = {"online": on, "final_state": b0, "refined": ref,
              "and": {k: on[k] & ref[k] for k in on}, "or": {k: on[k] | ref[k] for k in on}}
    for r in (3, 8, 16):
        combos[f"refined_in_dil{r}_online"] = {k: ref[k] & dil(on[k], r) for k in on}
    row = {k: {**counts(v, gt), "f1_mean": scores(v, gt)["f1"]} for k, v in combos.items()}
    rows[scene.name] = row
    print(scene.name, " ".join(f"{k} {v['f1_mean']:.4f}(fp {v['fp']} fn {v['fn']})" for k, v in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
