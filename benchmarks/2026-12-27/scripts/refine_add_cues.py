"""The cue parts (C_pix, C_feat, C_col, C: median / 90th percentile) at the pixels refinement adds, true
and false, at the online masks' true and false pixels and at the rest. GT poses, the cpu preset.
usage: refine_add_cues.py SCENE…"""
import os
import sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from common import refined_round

PARTS = ("pixel", "feature", "colour", "combined")
for scene in map(Path, sys.argv[1:]):
    r = refined_round(scene, record_cues=True)
    acc = {n: {p: [] for p in PARTS} for n in ("add_fp", "add_tp", "on_tp", "on_fp", "bg")}
    for k, c in zip(r["names"], r["cues"]):
        g, on, ref = r["gt"][k], r["online"][k], r["refined"][k]
        add = ref & ~on
        sets = {"add_fp": add & ~g, "add_tp": add & g, "on_tp": on & g, "on_fp": on & ~g, "bg": ~g & ~ref}
        for n, s in sets.items():
            for p in PARTS:
                acc[n][p].append(c[p][s])
    print(scene.name)
    for n, d in acc.items():
        cat = {p: np.concatenate(x) for p, x in d.items()}
        print(f"  {n:7s} n {len(cat['pixel']):7d} "
              + " ".join(f"{p} {np.median(x):.3f}/{np.percentile(x, 90):.3f}" for p, x in cat.items()))
