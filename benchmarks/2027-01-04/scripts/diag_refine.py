"""One scene's online round (GT poses, the `cpu` preset), then the preset's refinement: F1, precision and
recall of the online and refined masks (completed and before completion, and the refined state's own
masks), the pixels refinement adds (changed / unchanged) and their distance to the GT, and the frames
whose F1 moves by more than 0.01.

    python diag_refine.py SCENE[:CACHE_ROOT]
"""
import sys, os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from scipy import ndimage
from common import online_round, scene_setup
from oscd_core.change.online import refine
from oscd_core.eval.detect import scores

spec = sys.argv[1]
scene, _, root = spec.partition(":")
su = scene_setup(Path(scene), Path(root) if root else None)
det, on = online_round(su)
st = det.state
gt = su["gt"]
raw_on = st.kept_online_masks()
s2 = st.fork()
ref = refine(s2, progress=None)
ref_state = s2.masks()          # refined state's masks, no union, no completion
ref_raw = s2.refined_masks(whole_segments=False)
def pr(masks):
    tp = fp = fn = 0
    for n, m in masks.items():
        g = gt[n] if n in gt else gt[Path(n).stem]
        tp += (m & g).sum(); fp += (m & ~g).sum(); fn += (~m & g).sum()
    return tp / max(tp + fp, 1), tp / max(tp + fn, 1)
for name, m in [("online completed", on), ("online raw", raw_on), ("refined completed", ref), ("refined raw (union)", ref_raw), ("refined state", ref_state)]:
    p, r = pr(m)
    print(f"{name:22s} F1 {scores(m, gt)['f1']:.4f}  P {p:.4f} R {r:.4f}  flagged {np.mean([x.mean() for x in m.values()]):.4f}")
# pixels refined adds beyond online completed, and pixels refined drops
add_tp = add_fp = drop_tp = drop_fp = 0
dist = []
for n in on:
    g = gt[n] if n in gt else gt[Path(n).stem]
    a = ref[n] & ~on[n]; d = on[n] & ~ref[n]
    add_tp += (a & g).sum(); add_fp += (a & ~g).sum(); drop_tp += (d & g).sum(); drop_fp += (d & ~g).sum()
    if g.any():
        dt = ndimage.distance_transform_edt(~g)
        dist += list(dt[a & ~g])
print("refined adds", add_tp, "TP", add_fp, "FP; drops", drop_tp, "TP", drop_fp, "FP")
if dist:
    dist = np.array(dist); print("added FP distance to GT px: median", np.median(dist), "share <=5px", (dist <= 5).mean(), "<=15", (dist <= 15).mean())
# per frame F1 delta
for i, n in enumerate(on):
    f_on = scores({n: on[n]}, gt)["f1"]; f_ref = scores({n: ref[n]}, gt)["f1"]
    if abs(f_ref - f_on) > 0.01: print(i, n, f"{f_on:.3f} -> {f_ref:.3f}")
