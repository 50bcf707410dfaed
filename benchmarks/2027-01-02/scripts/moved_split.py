"""Round K's false flags (refined masks, off its own GT) inside the image hulls of earlier rounds' changes,
split by kind, by the box (before / after the change) and by the round that made it; hulls overlap, so
the shares do not add up. From a campaign store (site id `bench-site`, or SITE_ID and the store's round).

    python moved_split.py STORE SITE_DIR K [SITE_ID STORE_ROUND]
"""
import sys
from pathlib import Path
import numpy as np
from storage import CampaignStore
from oscd_core.eval.campaign import box_hull, _fit
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.synthetic import load_manifest
store, site_dir, k = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
site = CampaignStore(store).site(sys.argv[4] if len(sys.argv) > 4 else "bench-site")
kk = int(sys.argv[5]) if len(sys.argv) > 5 else k
m = load_manifest(site_dir); r = m["rounds"][k - 1]
names = [str(n) for n in site.view().frames(kk)["names"]]
masks = {Path(n).stem: site.masks(kk, j, "refined") for j, n in enumerate(names)}
gt = load_gt_masks(site_dir / r["gt_mask_dir"])
cams = {Path(n).stem: c for n, c in read_colmap_model(site_dir / r["inference_dir"] / "sparse_gt").cameras.items()}
earlier = [c for c in m["changes"] if c["round"] < k]
tot = sum(g.size for g in gt.values())
for kind in ("added", "removed", "moved", "surface"):
    for key in ("box_before", "box_after"):
        for rr in sorted({c["round"] for c in earlier}):
            cs = [c for c in earlier if c["kind"] == kind and c["round"] == rr and c.get(key)]
            if not cs: continue
            f = 0
            for n, g in gt.items():
                h = np.zeros(g.shape, bool)
                for c in cs: h |= box_hull(cams[n], c[key])
                f += int((_fit(masks.get(n), g.shape) & h & ~(g > 0)).sum())
            print(kind, key, "round", rr, f"{100 * f / tot:.2f} %")
