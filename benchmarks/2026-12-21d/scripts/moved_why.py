"""Round k's update on moved objects: how many of the object's Gaussians (in box_before) were removed,
how many new Gaussians lie in box_after, how many kept reference Gaussians remain in box_before \ box_after."""
import json, sys
from pathlib import Path
import numpy as np
from storage.store import CampaignStore
store_root = Path(sys.argv[1]); site_dir = Path(sys.argv[2]); k = int(sys.argv[3])
site = CampaignStore(store_root).site("bench-site")
ref = site.at(k - 1).reference_splat(); out = site.at(k).reference_splat()
rid = ref.ids.numpy(); oid = out.ids.numpy()
removed = ~np.isin(rid, oid); added = ~np.isin(oid, rid)
print(f"round {k}: ref {len(rid)} removed {removed.sum()} out {len(oid)} added {added.sum()}")
m = json.loads((site_dir / "manifest.json").read_text())
def inbox(p, b, pad=0.03):
    lo = np.array(b["min"]) - pad; hi = np.array(b["max"]) + pad
    return ((p >= lo) & (p <= hi)).all(1)
rm = ref.means.numpy(); om = out.means.numpy()
for c in m["rounds"][k - 1]["changes"]:
    if "box_before" not in c and "box_after" not in c: continue
    bb, ba = c.get("box_before"), c.get("box_after")
    s = f"{c['kind']:8s} {c['object_name']:14s} {c['params'] if c['kind']=='moved' else ''}"
    if bb:
        inb = inbox(rm, bb); s += f"\n   before-box ref {inb.sum()} removed {(inb & removed).sum()}"
        if ba: s += f" | before\\after ref {(inb & ~inbox(rm, ba)).sum()} removed {(inb & ~inbox(rm, ba) & removed).sum()}"
    if ba:
        ina = inbox(om, ba); s += f"\n   after-box out {ina.sum()} new {(ina & added).sum()} kept-ref {(ina & ~added).sum()}"
    print(s)
