import json, sys
from pathlib import Path
import numpy as np
from storage.store import CampaignStore
from oscd_core.gaussians import single_linkage
from oscd_core.gaussians import typical_spacing as _spacing
store_root = Path(sys.argv[1]); site_dir = Path(sys.argv[2]); k = int(sys.argv[3])
site = CampaignStore(store_root).site("bench-site")
ref = site.at(k - 1).reference_splat(); out = site.at(k).reference_splat()
rid = ref.ids.numpy(); oid = out.ids.numpy()
removed = ~np.isin(rid, oid); added = ~np.isin(oid, rid)
rm = ref.means.numpy().astype(np.float64); om = out.means.numpy().astype(np.float64)
sp = _spacing(rm); print("spacing", sp, "extent-ish", np.ptp(rm, 0))
m = json.loads((site_dir / "manifest.json").read_text())
objs = [(c["object_name"], c["kind"], c.get("box_before"), c.get("box_after")) for c in m["rounds"][k - 1]["changes"]]
def inbox(p, b, pad=0.03):
    lo = np.array(b["min"]) - pad; hi = np.array(b["max"]) + pad
    return ((p >= lo) & (p <= hi)).all(1)
for f in (1.0, 1.5, 2.0, 3.0):
    for name, pts in (("removed", rm[removed]), ("new", om[added])):
        lab = single_linkage(pts, f * sp)
        sizes = np.bincount(lab); big = np.argsort(-sizes)[:8]
        desc = []
        for c in big:
            if sizes[c] < 100: continue
            p = pts[lab == c]
            hits = [(o[0], int(inbox(p, o[2 if name == "removed" else 3]).sum())) for o in objs if o[2 if name == "removed" else 3]]
            hits = [h for h in hits if h[1] > 0.1 * len(p)]
            desc.append(f"{sizes[c]}:{hits}")
        print(f, name, " | ".join(desc))
