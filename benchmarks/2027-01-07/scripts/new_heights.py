import sys
import numpy as np, torch

from oscd_core.camera import floor_plane
from oscd_core.gaussians import typical_spacing
from oscd_core.pose import PoseIndex
from storage import CampaignStore
store = sys.argv[1]
site = CampaignStore(store).site("bench-site")
arrays, _ = site.view(round=0).pose_index()
cams = list(PoseIndex.from_arrays(arrays).cameras().values())
surv = site.reference_splat(round=0)
g = site.reference_splat(round=1)
pts = g.means.detach().numpy().astype(np.float64)
new = ~np.isin(g.ids.numpy(), surv.ids.numpy())
sp = typical_spacing(pts)
up, floor = floor_plane(cams, pts, 1.5 * sp)
h = pts @ up - floor
op = torch.sigmoid(g.opacity_logits.detach()).numpy().ravel()
bins = [-1, -0.2, -0.05, -0.02, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 3]
print("spacing", sp, "eps/2", 0.75 * sp)
for name, sel in (("old", ~new), ("new", new)):
    c, _ = np.histogram(h[sel], bins)
    print(name, dict(zip([f"{a}..{b}" for a, b in zip(bins[:-1], bins[1:])], c.tolist())))
    print("  median opacity per bin", [round(float(np.median(op[sel][(h[sel] >= a) & (h[sel] < b)])), 2) if ((h[sel] >= a) & (h[sel] < b)).any() else None for a, b in zip(bins[:-1], bins[1:])])
import json
from pathlib import Path
m = json.load(open(sys.argv[2]))
boxes = []
for c in m["changes"]:
    if c["round"] == 1:
        for k in ("box_before", "box_after"):
            if c.get(k): boxes.append((np.array(c[k]["min"]), np.array(c[k]["max"])))
for pad in (0.05, 0.15, 0.3):
    inside = np.zeros(len(pts), bool)
    for lo, hi in boxes:
        inside |= np.all((pts >= lo - pad) & (pts <= hi + pad), 1)
    print(f"pad {pad}: new inside boxes {inside[new].mean():.3f}, old inside {inside[~new].mean():.3f}; new outside boxes & off-floor(>0.04) {(~inside & new & (np.abs(h) > 0.04)).sum()}, their median opacity {np.median(op[~inside & new & (np.abs(h) > 0.04)]):.2f}")
# where the new outside ones are: distance to nearest old Gaussian
from scipy.spatial import cKDTree
d, _ = cKDTree(pts[~new]).query(pts[new])
print("new: distance to nearest old, percentiles 10/50/90:", np.percentile(d, [10, 50, 90]).round(3))
