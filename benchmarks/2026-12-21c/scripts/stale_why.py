"""Where round k's stale false positives come from (a campaign store): per stale FP pixel, the
reference's alpha there and the weight share of Gaussians added by earlier updates."""
import sys
from pathlib import Path
import numpy as np, torch
from oscd_core.camera import read_colmap_model
from oscd_core.eval.campaign import stale_regions_by_kind, load_gt_masks
from oscd_core.render import blend_weights
from storage.store import CampaignStore
torch.set_num_threads(1)
store_root = Path(sys.argv[1]); k = int(sys.argv[2]) if len(sys.argv) > 2 else 3
site_dir = Path("/work/cache/camp/site/bench_indoor_ff_s11_r3")
site = CampaignStore(store_root).site("bench-site")
ref = site.at(k - 1).reference_splat()
survey_ids = site.at(0).reference_splat().ids
round_of = {}
for j in range(1, k):
    ids_j = site.at(j).reference_splat().ids
    prev_ids = site.at(j - 1).reference_splat().ids
    for i in np.setdiff1d(ids_j.numpy(), prev_ids.numpy()):
        round_of[int(i)] = j
ids = ref.ids.numpy()
born = np.array([round_of.get(int(i), 0) for i in ids])
print("reference for round", k, len(ids), "Gaussians; born in round:", np.bincount(born))
view = site.at(k)
fr = view.frames(k)
names = [str(n) for n in fr["names"]]
model = read_colmap_model(site_dir / f"round_{k:03d}" / "inference_scene" / "sparse_gt")
cams = {Path(n).stem: c for n, c in model.cameras.items()}
stale = stale_regions_by_kind(site_dir, k, [None])[None]
gt = load_gt_masks(site_dir / f"round_{k:03d}" / "gt_mask")
tot = {"fp_stale": 0, "pix": 0}
acc = {"alpha": [], "new_share": [], "born1": [], "born2": []}
acc_tp = {"alpha": [], "new_share": []}
bw_new = torch.from_numpy(born > 0).float()
for i, n in enumerate(names):
    m = view.masks(k, i, "refined")
    cam = cams[n]
    s = stale[n]; g = gt[n] > 0 if gt[n].dtype != bool else gt[n]
    fp = m & s
    tot["fp_stale"] += int(fp.sum()); tot["pix"] += m.size
    bw = blend_weights(ref, cam, min_weight=1e-3)
    H, W = cam.height, cam.width
    def img(vals):
        out = torch.zeros(H * W); out.index_add_(0, bw.pixel.long(), bw.weight * vals[bw.gaussian.long()]); return out.reshape(H, W).numpy()
    alpha = img(torch.ones(len(ids)))
    newa = img(bw_new)
    b1 = img(torch.from_numpy(born == 1).float()); b2 = img(torch.from_numpy(born == 2).float())
    share = newa / np.maximum(alpha, 1e-6)
    acc["alpha"].append(alpha[fp]); acc["new_share"].append(share[fp]); acc["born1"].append(b1[fp]); acc["born2"].append(b2[fp])
    tp = m & g
    acc_tp["alpha"].append(alpha[tp]); acc_tp["new_share"].append(share[tp])
print("stale FP share of pixels", tot["fp_stale"] / tot["pix"])
a = {kk: np.concatenate(v) for kk, v in acc.items()}
t = {kk: np.concatenate(v) for kk, v in acc_tp.items()}
q = lambda x: np.round(np.percentile(x, [10, 25, 50, 75, 90]), 3)
print("stale FP alpha pct", q(a["alpha"]), "new-Gaussian weight share", q(a["new_share"]))
print("  share > 0.5:", (a["new_share"] > 0.5).mean(), " alpha < 0.5:", (a["alpha"] < 0.5).mean())
print("  born1 weight median", np.median(a["born1"]), "born2", np.median(a["born2"]))
print("TP alpha pct", q(t["alpha"]), "new share", q(t["new_share"]))
# a picture of the worst frame: frame | render of the round's reference | refined mask (red: stale FP, green TP) | new share
import cv2
from oscd_core.io import read_image
from oscd_core.render import rasterize
worst = max(range(len(names)), key=lambda i: int((view.masks(k, i, "refined") & stale[names[i]]).sum()))
rows = []
for i in sorted({worst, (worst + 8) % len(names), (worst + 16) % len(names)}):
    n = names[i]; cam = cams[n]
    im = read_image(site_dir / f"round_{k:03d}" / "inference_scene" / "images" / f"{n}.png")
    im = cv2.resize(im, (cam.width, cam.height))
    r = rasterize(ref, cam, backend="numba").color.clamp(0, 1).detach().numpy()
    m = view.masks(k, i, "refined"); g = gt[n] > 0
    vis = np.zeros_like(im); vis[m & stale[n]] = (1, 0, 0); vis[m & g] = (0, 1, 0); vis[(~m) & g] = (0, 0, 1)
    vis[m & ~g & ~stale[n]] = (1, 1, 0)
    bw = blend_weights(ref, cam, min_weight=1e-3)
    o = torch.zeros(cam.height * cam.width); o.index_add_(0, bw.pixel.long(), bw.weight * bw_new[bw.gaussian.long()])
    nw = np.repeat(o.reshape(cam.height, cam.width, 1).clamp(0, 1).numpy(), 3, 2)
    rows.append(np.concatenate([im, r, vis, nw], 1))
out = (np.concatenate(rows, 0) * 255).astype(np.uint8)
cv2.imwrite(f"/work/exp/s15/stale_round{k}.png", out[..., ::-1])
print("wrote picture, frames", worst)
