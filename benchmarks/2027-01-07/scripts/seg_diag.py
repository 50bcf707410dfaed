import sys
import numpy as np, torch

from oscd_core.gaussians import single_linkage, typical_spacing
from oscd_core.camera import floor_plane
from oscd_core.change.segments import reference_segments
from oscd_core.pose import PoseIndex
from storage import CampaignStore
store, k = sys.argv[1], int(sys.argv[2])
site = CampaignStore(store).site("bench-site")
arrays, _ = site.view(round=0).pose_index()
cams = list(PoseIndex.from_arrays(arrays).cameras().values())
surv = site.reference_splat(round=0)
sids = set(surv.ids.numpy().tolist())
for r in range(0, k + 1):
    g = site.reference_splat(round=r)
    pts = g.means.detach().numpy().astype(np.float64)
    new = ~np.isin(g.ids.numpy(), np.array(sorted(sids)))
    sp = typical_spacing(pts); sp_old = typical_spacing(pts[~new])
    op = torch.sigmoid(g.opacity_logits.detach()).numpy().ravel() if True else None
    scales = torch.exp(g.log_scales.detach()).numpy().max(1) if hasattr(g, 'log_scales') else None
    print(f"round {r}: N {len(pts)} new {new.sum()} spacing {sp:.4f} (old only {sp_old:.4f})")
    if op is not None:
        print("  opacity median old/new", np.median(op[~new]), np.median(op[new]) if new.any() else None)
    if scales is not None:
        print("  max scale median old/new", np.median(scales[~new]), np.median(scales[new]) if new.any() else None)
    for link in (1.5, 3.0):
        eps = link * sp
        up, floor = floor_plane(cams, pts, eps)
        off = np.abs(pts @ up - floor) > 0.5 * eps if floor is not None else np.ones(len(pts), bool)
        lab = single_linkage(pts[off], eps)
        size = np.sort(np.bincount(lab))[::-1]
        print(f"  link {link}: off-floor {off.sum()} (new {(off & new).sum()}), comps≥50 {(size>=50).sum()}, top sizes {size[:6].tolist()}, max_share {0.1*len(pts):.0f}")
    seg = reference_segments(g, cams)
    print("  segments", int(seg.max()) + 1, "share", round(float((seg >= 0).mean()), 3), "new in segs", int(((seg >= 0) & new).sum()))
