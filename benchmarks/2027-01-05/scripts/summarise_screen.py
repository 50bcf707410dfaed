"""Group means of screens (`fusion_screen.py`, `refine_add_screen.py` JSON): dev s11–s16, real lund
s0–s2, held-out s21–s26, resurveyed s11 rounds; online / refined F1 and the scenes where refined < online.

    python summarise_screen.py NAME=A_a.json,A_b.json [NAME=...]
"""
import json
import sys

import numpy as np

GROUPS = {"dev": lambda k: any(f"_s1{i}" in k for i in range(1, 7)) and "resurvey" not in k,
          "real": lambda k: "lund" in k, "held-out": lambda k: any(f"_s2{i}" in k for i in range(1, 7)),
          "resurveyed": lambda k: "resurvey" in k}


def main():
    for arg in sys.argv[1:]:
        name, files = arg.split("=", 1)
        rows = {}
        for f in files.split(","):
            rows.update(json.load(open(f)))
        cells = []
        for g, pick in GROUPS.items():
            sel = [v for k, v in rows.items() if pick(k)]
            if sel:
                cells.append(f"{g} {np.mean([v['online'] for v in sel]):.4f} / {np.mean([v['refined'] for v in sel]):.4f}")
        worse = [f"{k.split('/')[-1]} {v['refined'] - v['online']:+.4f}" for k, v in rows.items()
                 if v["refined"] < v["online"]]
        print(f"{name:>12} ({len(rows)}): " + " | ".join(cells) + " | refined < online: " + ", ".join(worse))


if __name__ == "__main__":
    main()
