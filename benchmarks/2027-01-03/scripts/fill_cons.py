"""Per filled segment: its flagged pixels' multi-view consistency (share whose dominant Gaussian is flagged
in >= 75 % of the views where it is dominant, seen in >= 2) against the share of its added pixels that are GT."""
import os
import sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pathlib import Path
import numpy as np
from fill3d import raw_round, segments

from oscd_core.change.segments import pixel_segments

def dominant(view, min_w=0.25):
    """Each pixel's dominant Gaussian (−1: none): `pixel_segments` with every Gaussian a segment of its own."""
    return pixel_segments(view, np.arange(view.n_gaussians, dtype=np.int32), min_w).astype(np.int64).reshape(
        view.height, view.width)

for spec in sys.argv[1:]:
    scene = spec.partition(":")[0]
    su, det, on, ref = raw_round(spec)
    st = det.state
    seg, info = segments(su["ref"], list(su["poses"].values()))
    N, n = len(seg), seg.max() + 1
    dom = {v.name: dominant(v) for v in st.views}
    seen, flag = np.zeros(N), np.zeros(N)
    for k, m in ref.items():
        g = dom[k]; s = g >= 0
        u = np.unique(g[s]); seen[u] += 1
        uf = np.unique(g[s & m]); flag[uf] += 1
    cons = (seen >= 2) & (flag >= 0.75 * np.maximum(seen, 1))
    hit, tot, chit, add, addgt = (np.zeros(n) for _ in range(5))
    for k, m in ref.items():
        g = dom[k]; s = g >= 0; l = np.where(s, seg[np.maximum(g, 0)], -1); sl = l >= 0
        gt = su["gt"][k] > 0
        tot += np.bincount(l[sl], minlength=n); hit += np.bincount(l[sl & m], minlength=n)
        c = sl & m & cons[np.maximum(g, 0)]
        chit += np.bincount(l[c], minlength=n)
        add += np.bincount(l[sl & ~m], minlength=n); addgt += np.bincount(l[sl & ~m & gt], minlength=n)
    print(Path(scene).name, "views", len(dom))
    for i in np.argsort(-tot):
        if tot[i] > 0 and hit[i] >= 0.3 * tot[i]:
            print(f"  seg {i}: px {int(tot[i])}, hit {hit[i] / tot[i]:.2f}, consistent-of-hit {chit[i] / max(hit[i], 1):.2f}, "
                  f"consistent-of-all {chit[i] / tot[i]:.2f}, adds {int(add[i])} GT {addgt[i] / max(add[i], 1):.2f}")
