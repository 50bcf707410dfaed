"""Score (the fused_cue mask's (1-w) m + w C/2) on the pixels a fill adds: GT ones against the rest."""
import os
import sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pathlib import Path
import numpy as np
from fill3d import pixel_labels, raw_round, segments
for spec in sys.argv[1:]:
    scene = spec.partition(":")[0]
    su, det, on, ref = raw_round(spec)
    st = det.state
    seg, info = segments(su["ref"], list(su["poses"].values()))
    n = seg.max() + 1
    labels, score = {}, {}
    w = st.config.cue_weight
    for i, v in enumerate(st.views):
        labels[v.name] = pixel_labels(v, seg)
        m = st.change_map(i).numpy()
        score[v.name] = (1 - w) * m + w * 0.5 * v.cue.reshape(v.height, v.width).numpy()
    hit, tot = np.zeros(n), np.zeros(n)
    for k, m in ref.items():
        l = labels[k]; s = l >= 0
        tot += np.bincount(l[s], minlength=n); hit += np.bincount(l[s & m], minlength=n)
    take = hit >= 0.3 * np.maximum(tot, 1)
    good, bad = [], []
    for k, m in ref.items():
        l = labels[k]; a = (l >= 0) & take[np.maximum(l, 0)] & ~m
        g = su["gt"][k] > 0
        good.append(score[k][a & g]); bad.append(score[k][a & ~g])
    good, bad = np.concatenate(good), np.concatenate(bad)
    q = (10, 25, 50, 75, 90)
    print(Path(scene).name, "GT adds", len(good), np.round(np.percentile(good, q), 3) if len(good) else "-",
          "| false adds", len(bad), np.round(np.percentile(bad, q), 3) if len(bad) else "-")
    for thr in (0.05, 0.1, 0.15, 0.2, 0.25, 0.3):
        print(f"   score>{thr}: GT adds kept {np.mean(good > thr) if len(good) else 0:.2f}, false kept {np.mean(bad > thr) if len(bad) else 0:.2f}")
