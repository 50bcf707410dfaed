"""Refinement's additions gated after the fact (GT poses, the cpu preset): online ∪ (refined ∧ gate) with
gates on the frame's C_pix ('pix>t') or max(C_pix, C_col) ('pixcol>t'), on the distance to the online
mask ('far r': more than r px from it), on components disjoint from ('disjoint') or touching ('touch')
the online mask; 'oracle' keeps only the true additions. One online round and one refinement per scene.
usage: refine_gates.py OUT.json SCENE…"""
import os
import sys
import json
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import cv2
import numpy as np
from common import refined_round
from oscd_core.eval.detect import scores


def touching(add, on):
    n, lab = cv2.connectedComponents((add | on).astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[np.unique(lab[on])] = True
    keep[0] = False
    return add & keep[lab]


out = Path(sys.argv[1])
rows = json.loads(out.read_text()) if out.exists() else {}
for scene in map(Path, sys.argv[2:]):
    if scene.name in rows:
        continue
    r = refined_round(scene, record_cues=True)
    on, ref, gt, names, cs = r["online"], r["refined"], r["gt"], r["names"], r["cues"]
    add = {k: ref[k] & ~on[k] for k in names}
    gated = lambda keep: scores({k: on[k] | (add[k] & keep(k, c)) for k, c in zip(names, cs)}, gt)["f1"]  # noqa: E731
    row = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"], "oracle": gated(lambda k, c: gt[k]),
           "flag_on": float(np.mean([on[k].mean() for k in names])),
           "flag_ref": float(np.mean([ref[k].mean() for k in names]))}
    for t in (0.1, 0.15, 0.2, 0.25, 0.3, 0.4):
        row[f"pix>{t}"] = gated(lambda k, c: c["pixel"] > t)
    for t in (0.1, 0.15, 0.2):
        row[f"pixcol>{t}"] = gated(lambda k, c: np.maximum(c["pixel"], c.get("colour", 0 * c["pixel"])) > t)
    for rr in (1, 2, 3, 5):
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rr + 1, 2 * rr + 1))
        row[f"far{rr}"] = gated(lambda k, c: ~cv2.dilate(on[k].astype(np.uint8), ker).astype(bool))
    row["disjoint"] = gated(lambda k, c: ~touching(add[k], on[k]))
    row["touch"] = gated(lambda k, c: touching(add[k], on[k]))
    rows[scene.name] = row
    print(scene.name, " ".join(f"{k} {v:.4f}" for k, v in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
