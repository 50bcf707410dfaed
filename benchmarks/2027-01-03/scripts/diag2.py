"""Per filled segment (implementation, link L, fill t, refined masks): Gaussians, pixels, flagged share,
GT share of its pixels, added pixels and their GT share."""
import os
import sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from common import online_round, scene_setup
from oscd_core.change.online import refine
from oscd_core.change.segments import pixel_segments, reference_segments
link, t = float(sys.argv[1]), float(sys.argv[2])
for spec in sys.argv[3:]:
    scene, _, root = spec.partition(":")
    su = scene_setup(Path(scene), Path(root) if root else None)
    det, _ = online_round(su)
    st = det.state
    refine(st, progress=None)
    raw = st.refined_masks(whole_segments=False)
    seg = reference_segments(su["ref"].gaussians, list(su["ref"].cameras.values()), link, None)
    n = seg.max() + 1
    hit, tot, gtp, add, addgt = (np.zeros(n) for _ in range(5))
    for i, v in enumerate(st.views):
        l = pixel_segments(v, seg); m = raw[v.name].reshape(-1); g = (su["gt"][v.name] > 0).reshape(-1); s = l >= 0
        tot += np.bincount(l[s], minlength=n); hit += np.bincount(l[s & m], minlength=n)
        gtp += np.bincount(l[s & g], minlength=n); add += np.bincount(l[s & ~m], minlength=n)
        addgt += np.bincount(l[s & ~m & g], minlength=n)
    print(Path(scene).name, "segments", n, "in segments", round(float((seg >= 0).mean()), 3))
    for i in np.argsort(-tot):
        if tot[i] and hit[i] >= t * tot[i]:
            print(f"  seg {i}: {int((seg == i).sum())} G, px {int(tot[i])}, hit {hit[i] / tot[i]:.2f}, GT {gtp[i] / tot[i]:.2f}, "
                  f"adds {int(add[i])} GT {addgt[i] / max(add[i], 1):.2f}")
