"""Round k's refined flags inside each earlier change's box hulls (outside round k's GT), within 10 px of the
GT or farther, and how many of them Gaussians an update added render. usage: stale_obj.py SITE STORE K"""
import sys
from pathlib import Path
import numpy as np, cv2
from storage import CampaignStore
from oscd_core.eval.campaign import changes_hull, _fit
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.synthetic import load_manifest
site_dir, store, k = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
site = CampaignStore(store).site("bench-site")
man = load_manifest(site_dir); rnd = next(r for r in man["rounds"] if r["round"] == k)
model = read_colmap_model(site_dir / rnd["inference_dir"] / "sparse_gt")
gt = load_gt_masks(site_dir / rnd["gt_mask_dir"])
names = [str(n) for n in site.view().frames(k)["names"]]
masks = {Path(n).stem: site.masks(k, j, "refined") for j, n in enumerate(names)}
earlier = [c for c in man["changes"] if c["round"] < k]
tot = 0; acc = {}
for name, cam in model.cameras.items():
    stem = Path(name).stem; g = _fit(gt[stem], (cam.height, cam.width)); m = _fit(masks[stem], g.shape)
    near = cv2.distanceTransform((~g).astype(np.uint8), cv2.DIST_L2, 5) <= 10
    tot += g.size
    for c in earlier:
        h = changes_hull(cam, [c]) & ~g
        key = f"r{c['round']} {c['kind']} {c['object_name']}"
        a = acc.setdefault(key, [0, 0, 0])
        a[0] += int(h.sum()); a[1] += int((h & m & near).sum()); a[2] += int((h & m & ~near).sum())
for key, (area, fn, ff) in sorted(acc.items(), key=lambda kv: -(kv[1][1] + kv[1][2])):
    print(f"{key:28s} hull {100*area/tot:.2f}%  flagged within 10 px of GT {100*fn/tot:.3f}%  farther {100*ff/tot:.3f}%")
from oscd_core.eval.campaign import added_regions
added = added_regions(site_dir, k, site.reference_splat(round=k - 1), site.reference_splat(round=0).ids)
fa = fs = 0
for name, cam in model.cameras.items():
    stem = Path(name).stem; g = _fit(gt[stem], (cam.height, cam.width)); m = _fit(masks[stem], g.shape)
    h = changes_hull(cam, earlier) & ~g & m
    fa += int((h & added[stem]).sum()); fs += int((h & ~added[stem]).sum())
print(f"stale flags rendered mostly by added Gaussians {100*fa/tot:.3f}%, by survey ones {100*fs/tot:.3f}%")
