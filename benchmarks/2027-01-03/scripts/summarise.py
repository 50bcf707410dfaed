import os
import json, sys
r = json.load(open(sys.argv[1]))
groups = {"dev": [k for k in r if k.startswith("bench_") and k[-2:] in ("11","12","13","14","15","16")],
          "real": [k for k in r if k.startswith("lund")], "test": [k for k in r if k.startswith("bench_") and k[-2] == "2"],
          "resurvey": [k for k in r if k.startswith("resurvey")]}
keys = [k for k in r["lund_s0"] if "/t" in k]
print("variant          " + "  ".join(f"{g:>14}" for g in groups) + "   worst delta on / ref")
for k in ["base"] + keys:
    cells = []
    for g, names in groups.items():
        on = sum(r[n][k]["online"] for n in names) / len(names); ref = sum(r[n][k]["refined"] for n in names) / len(names)
        cells.append(f"{on:.4f}/{ref:.4f}")
    wo = min((r[n][k]["online"] - r[n]["base"]["online"], n) for n in r)
    wr = min((r[n][k]["refined"] - r[n]["base"]["refined"], n) for n in r)
    ron = sum(r[n][k]["refined"] < r[n][k]["online"] for n in r)
    print(f"{k:16s} " + "  ".join(f"{c:>14}" for c in cells), f"  {wo[0]:+.4f} {wo[1][-8:]} / {wr[0]:+.4f} {wr[1][-8:]}  ref<on {ron}")
