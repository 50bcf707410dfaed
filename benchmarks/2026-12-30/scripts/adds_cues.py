"""The cue components (10th / 50th / 90th percentiles) at one GT-pose round's refined-addition pixels (false,
right), its online masks' false and right pixels and the missed ones. usage: adds_cues.py SCENE"""
import os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np, cv2
from common import refined_round
r = refined_round(Path(sys.argv[1]), record_cues=True)
gt = r["gt"]; acc = {}
for name in r["names"]:
    o, f = r["online"][name], r["refined"][name]
    g = gt[name]
    if g.shape != o.shape: g = cv2.resize(g.astype(np.uint8), o.shape[::-1], interpolation=cv2.INTER_NEAREST).astype(bool)
    c = r["cues"][r["names"].index(name)] if isinstance(r["cues"], list) else r["cues"][name]
    sets = {"added false": f & ~o & ~g, "added right": f & ~o & g, "online false": o & ~g, "online right": o & g,
            "missed": ~f & g}
    for k, m in sets.items():
        for comp in ("pixel", "feature", "colour", "combined"):
            if comp in c:
                acc.setdefault((k, comp), []).append(c[comp][m])
for k in ("added false", "added right", "online false", "online right", "missed"):
    row = []
    for comp in ("pixel", "feature", "colour", "combined"):
        v = np.concatenate(acc.get((k, comp), [np.zeros(0)]))
        if v.size:
            row.append(f"{comp} {np.percentile(v, 10):.2f}/{np.median(v):.2f}/{np.percentile(v, 90):.2f}")
    print(f"{k:13s} n={np.concatenate(acc[(k, 'pixel')]).size:7d}  " + "  ".join(row))
