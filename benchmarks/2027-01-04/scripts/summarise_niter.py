"""Means per suite of `niter_screen.py` JSON files: online / refined F1 per variant, and the scenes whose
refined F1 is below their online F1.

    python summarise_niter.py A.json [B.json ...]
"""
import json
import sys

rows = {}
for f in sys.argv[1:]:
    rows.update(json.load(open(f)))
groups = {"dev": [k for k in rows if k.startswith("bench_") and k[-2] == "1"],
          "real": [k for k in rows if k.startswith("lund")],
          "held-out": [k for k in rows if k.startswith("bench_") and k[-2] == "2"],
          "resurveyed": [k for k in rows if k.startswith("resurvey")]}
variants = list(next(iter(rows.values())))
print(f"{'variant':10s}" + "".join(f"{g + f' ({len(n)})':>20s}" for g, n in groups.items()) + "   refined < online")
for v in variants:
    cells = []
    for g, names in groups.items():
        names = [n for n in names if v in rows[n]]
        on = sum(rows[n][v]["online"] for n in names) / max(len(names), 1)
        ref = sum(rows[n][v]["refined"] for n in names) / max(len(names), 1)
        cells.append(f"{on:.4f} / {ref:.4f}")
    worse = [f"{n[-3:]} {rows[n][v]['refined'] - rows[n][v]['online']:+.4f}" for n in rows
             if v in rows[n] and rows[n][v]["refined"] < rows[n][v]["online"]]
    print(f"{v:10s}" + "".join(f"{c:>20s}" for c in cells) + "   " + ", ".join(worse))
