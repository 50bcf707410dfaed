"""Refinement's additions (refined minus online masks) per frame: true and false pixels, the false ones'
median distance to the GT, the frame's cue C and the fused m (refined / online) there, and their
8-connected components. GT poses, the cpu preset. usage: refine_adds.py SCENE…"""
import os
import sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from scipy import ndimage
from common import refined_round
from oscd_core.eval.detect import scores

for scene in map(Path, sys.argv[1:]):
    r = refined_round(scene)
    on, ref, gt, st = r["online"], r["refined"], r["gt"], r["state"]
    print(scene.name, "online", scores(on, gt)["f1"], "refined", scores(ref, gt)["f1"])
    tot = {"tp": 0, "fp": 0}
    for i, v in enumerate(st.views):
        k = v.name
        g = gt[k]
        add = ref[k] & ~on[k]
        cue = v.cue.reshape(v.height, v.width).numpy()
        dist = ndimage.distance_transform_edt(~g)
        fp, tp = add & ~g, add & g
        tot["tp"] += int(tp.sum())
        tot["fp"] += int(fp.sum())
        lab, n = ndimage.label(fp)
        sizes = ndimage.sum(fp, lab, range(1, n + 1)) if n else []
        med = lambda a, s: np.median(a[s]) if s.any() else 0   # noqa: E731
        print(f" {i:2d} {k}: gt {g.sum():6d} on_fp {(on[k] & ~g).sum():5d} on_fn {(g & ~on[k]).sum():5d} "
              f"add tp {tp.sum():5d} fp {fp.sum():5d} fp_dist med {med(dist, fp):.1f} fp_cue {med(cue, fp):.2f} "
              f"tp_cue {med(cue, tp):.2f} fp_m {med(r['m_refined'][k], fp):.2f}/{med(r['m_online'][k], fp):.2f} "
              f"comps {n} largest {int(max(sizes)) if n else 0}")
    print(tot)
