"""False positives by distance from the GT changes (≤ 3, 3–10, 10–30, > 30 px) and misses, as shares of all
pixels, online and refined; GT poses, the cpu preset. usage: fp_bands.py SCENE…"""
import os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np, cv2
from common import refined_round
for scene in map(Path, sys.argv[1:]):
    r = refined_round(scene)
    out = []
    for kind in ("online", "refined"):
        b = np.zeros(4); fn = 0; tot = 0
        for k, m in r[kind].items():
            g = r["gt"][k]
            d = cv2.distanceTransform((~g).astype(np.uint8), cv2.DIST_L2, 5)
            f = m & ~g
            b += [(f & (d <= 3)).sum(), (f & (d > 3) & (d <= 10)).sum(), (f & (d > 10) & (d <= 30)).sum(), (f & (d > 30)).sum()]
            fn += (~m & g).sum(); tot += g.size
        out.append(f"{kind}: FP ≤3 px {100*b[0]/tot:.2f}% 3–10 {100*b[1]/tot:.2f}% 10–30 {100*b[2]/tot:.2f}% >30 {100*b[3]/tot:.2f}% | FN {100*fn/tot:.2f}%")
    print(scene.name, " || ".join(out), flush=True)
