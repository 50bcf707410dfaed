import sys
from pathlib import Path
import numpy as np, cv2, torch
from oscd_core.camera import read_colmap_model
from oscd_core.eval.campaign import stale_regions_by_kind, load_gt_masks
from oscd_core.io import read_image
from oscd_core.render import rasterize
from storage.store import CampaignStore
store_root = Path(sys.argv[1]); k = int(sys.argv[2])
site_dir = Path("/work/cache/camp/site/bench_indoor_ff_s11_r3")
site = CampaignStore(store_root).site("bench-site")
v = site.at(k); names = [str(n) for n in v.frames(k)["names"]]
ref = site.at(k - 1).reference_splat(); ref0 = site.at(0).reference_splat()
model = read_colmap_model(site_dir / f"round_{k:03d}" / "inference_scene" / "sparse_gt")
cams = {Path(n).stem: c for n, c in model.cameras.items()}
kinds = stale_regions_by_kind(site_dir, k); allst = stale_regions_by_kind(site_dir, k, [None])[None]
gt = load_gt_masks(site_dir / f"round_{k:03d}" / "gt_mask")
far = {}
for i, n in enumerate(names):
    g = gt[n] > 0
    dist = cv2.distanceTransform((~g).astype(np.uint8), cv2.DIST_L2, 5) if g.any() else np.full(g.shape, 1e9, np.float32)
    far[n] = v.masks(k, i, "refined") & allst[n] & (dist > 10)
for kind, reg in kinds.items():
    print(kind, sum((far[n] & reg[n]).sum() for n in names) / sum(far[n].size for n in names))
order = sorted(range(len(names)), key=lambda i: -far[names[i]].sum())[:3]
rows = []
for i in order:
    n = names[i]; cam = cams[n]
    im = cv2.resize(read_image(site_dir / f"round_{k:03d}" / "inference_scene" / "images" / f"{n}.png"), (cam.width, cam.height))
    r = rasterize(ref, cam, backend="numba").color.clamp(0, 1).detach().numpy()
    r0 = rasterize(ref0, cam, backend="numba").color.clamp(0, 1).detach().numpy()
    ov = im.copy(); ov[far[n]] = ov[far[n]] * 0.3 + np.array([0.7, 0, 0]); ov[gt[n] > 0] = ov[gt[n] > 0] * 0.5 + np.array([0, 0.5, 0])
    rows.append(np.concatenate([ov, r, r0], 1))
cv2.imwrite(f"/work/exp/s15/far_r{k}.png", (np.concatenate(rows, 0) * 255).astype(np.uint8)[..., ::-1])
print("frames", order)
