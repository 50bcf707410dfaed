"""Round k's stale false positives: distance to the nearest pixel of round k's own GT change."""
import sys
from pathlib import Path
import numpy as np, cv2
from oscd_core.eval.campaign import stale_regions_by_kind, load_gt_masks
from storage.store import CampaignStore
store_root = Path(sys.argv[1]); k = int(sys.argv[2])
site_dir = Path("/work/cache/camp/site/bench_indoor_ff_s11_r3")
site = CampaignStore(store_root).site("bench-site")
v = site.at(k); names = [str(n) for n in v.frames(k)["names"]]
stale = stale_regions_by_kind(site_dir, k, [None])[None]; gt = load_gt_masks(site_dir / f"round_{k:03d}" / "gt_mask")
for kind in ("refined", "online"):
    d_all = []; tot = 0
    for i, n in enumerate(names):
        m = v.masks(k, i, kind); g = gt[n] > 0
        fp = m & stale[n]; tot += m.size
        dist = cv2.distanceTransform((~g).astype(np.uint8), cv2.DIST_L2, 5) if g.any() else np.full(g.shape, 1e9, np.float32)
        d_all.append(dist[fp])
    d = np.concatenate(d_all)
    print(kind, "stale FP", len(d) / tot, "within 5/10/20 px of a current change:", [(d <= r).mean().round(3) for r in (5, 10, 20)],
          "far (>20 px) share of pixels:", (d > 20).sum() / tot)
