"""Run at 5545d66 (before the refitted C_feat became the default). Object-level completion of the masks, after the fact: the render of R_ref cut into segments
(Felzenszwalb's graph segmentation, `scale`), and a segment no larger than `max_share` of the frame
whose flagged share is at least `t` flagged whole. A moved object's old silhouette, or a recoloured
surface, is one segment of the render, while the cues see mostly its edges (the interior of a table top
moved by a few cm looks the same). Online and refined masks of one round each (GT poses, cpu preset).
usage: segment_fill.py OUT.json SCENE…"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from skimage.segmentation import felzenszwalb
from common import scene_setup
from oscd_core.change.online import OnlineDetector, detect_online, refine
from oscd_core.eval.detect import scores

VARIANTS = [(s, t, a) for s in (100, 300) for t in (0.3, 0.5, 0.7) for a in (0.1,)]


def fill(mask, seg, t, max_share):
    ids = seg.reshape(-1)
    n = np.bincount(ids)
    f = np.bincount(ids, weights=mask.reshape(-1).astype(float), minlength=len(n))
    take = (f >= t * n) & (n <= max_share * mask.size) & (f > 0)
    return mask | take[seg]


out = Path(sys.argv[1])
rows = json.loads(out.read_text()) if out.exists() else {}
for scene in map(Path, sys.argv[2:]):
    if scene.name in rows:
        continue
    su = scene_setup(scene)
    det = OnlineDetector(su["ref"], su["index"], su["cfg"], keep_views=True)
    on = {r.name: r.mask for r in detect_online(su["ref"], su["index"], su["frames"], su["cfg"], detector=det,
                                                poses=su["poses"], progress=False, sequential=True)}
    ref = refine(det.state, progress=None)
    gt = su["gt"]
    segs = {}
    row = {"base": {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"],
                    "flag_online": float(np.mean([m.mean() for m in on.values()]))}}
    for s, t, a in VARIANTS:
        if s not in segs:
            segs[s] = {n: felzenszwalb(np.asarray(det.renders[n], np.float64), scale=s, sigma=0.8, min_size=20)
                       for n in on}
        o = {n: fill(m, segs[s][n], t, a) for n, m in on.items()}
        r = {n: fill(m, segs[s][n], t, a) for n, m in ref.items()}
        row[f"s{s}/t{t}/a{a}"] = {"online": scores(o, gt)["f1"], "refined": scores(r, gt)["f1"],
                                 "flag_online": float(np.mean([m.mean() for m in o.values()]))}
    rows[scene.name] = row
    print(scene.name, " | ".join(f"{k} {v['online']:.4f}/{v['refined']:.4f}" for k, v in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
