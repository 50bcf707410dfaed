"""Round j's new Gaussians: share of their blending weight (over round j's frames) that lies on
round j's refined masks; and how that share is distributed at round k's stale FP and TP pixels."""
import sys
from pathlib import Path
import numpy as np, torch
from oscd_core.camera import read_colmap_model
from oscd_core.eval.campaign import stale_regions_by_kind, load_gt_masks
from oscd_core.render import blend_weights
from storage.store import CampaignStore
torch.set_num_threads(1)
store_root = Path(sys.argv[1]); j = 2; k = 3
site_dir = Path("/work/cache/camp/site/bench_indoor_ff_s11_r3")
site = CampaignStore(store_root).site("bench-site")
after_j = site.at(j).reference_splat(); before_j = site.at(j - 1).reference_splat()
born = ~torch.isin(after_j.ids, before_j.ids)
def cams_of(r):
    model = read_colmap_model(site_dir / f"round_{r:03d}" / "inference_scene" / "sparse_gt")
    return {Path(n).stem: c for n, c in model.cameras.items()}
cj = cams_of(j); vj = site.at(j); names_j = [str(n) for n in vj.frames(j)["names"]]
tot = torch.zeros(len(after_j)); inm = torch.zeros(len(after_j))
for i, n in enumerate(names_j):
    bw = blend_weights(after_j, cj[n], min_weight=1e-3)
    m = torch.from_numpy(vj.masks(j, i, "refined").reshape(-1))
    tot.index_add_(0, bw.gaussian.long(), bw.weight)
    sel = m[bw.pixel.long()]
    inm.index_add_(0, bw.gaussian.long()[sel], bw.weight[sel])
share = inm / tot.clamp_min(1e-9)
b = born.numpy(); s = share.numpy()
print("round", j, "new:", b.sum(), "share on the masks pct (by count)", np.round(np.percentile(s[b], [10, 25, 50, 75, 90]), 3),
      "unseen (tot<1e-6):", int((tot[born] < 1e-6).sum()))
print("  share < 0.5:", (s[b] < 0.5).mean(), "< 0.2:", (s[b] < 0.2).mean())
ck = cams_of(k); vk = site.at(k); names_k = [str(n) for n in vk.frames(k)["names"]]
stale = stale_regions_by_kind(site_dir, k, [None])[None]; gt = load_gt_masks(site_dir / f"round_{k:03d}" / "gt_mask")
ref_k = after_j   # round k's reference
lowj = torch.from_numpy(b & (s < 0.5)).float(); newj = born.float()
acc = {"fp": [0, 0, 0], "tp": [0, 0, 0], "tn": [0, 0, 0]}
for i, n in enumerate(names_k):
    bw = blend_weights(ref_k, ck[n], min_weight=1e-3)
    H, W = ck[n].height, ck[n].width
    def img(v):
        o = torch.zeros(H * W); o.index_add_(0, bw.pixel.long(), bw.weight * v[bw.gaussian.long()]); return o.reshape(H, W).numpy()
    a_new, a_low = img(newj), img(lowj)
    m = vk.masks(k, i, "refined"); g = gt[n] > 0
    for key, sel in (("fp", m & stale[n]), ("tp", m & g), ("tn", ~m & ~g)):
        acc[key][0] += sel.sum(); acc[key][1] += a_new[sel].sum(); acc[key][2] += a_low[sel].sum()
for key, (npx, wn, wl) in acc.items():
    print(key, "pixels", npx, "mean weight of round-2 new", wn / npx, "of those mostly off the masks", wl / npx)
