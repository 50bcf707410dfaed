"""Per-change recall of round K of a campaign site, detected on GT poses against the store's splat as round
K-1 left it ('stored') or the survey ('survey'). usage: round_recall.py STORE SITE_DIR K stored|survey [SECTION.KEY=VALUE…]"""
import os, sys
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import frames_from_folder, refine
from oscd_core.config import parse_assignments
from oscd_core.eval.campaign import changes_hull, round_errors
from oscd_core.eval.detect import scores
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.pose import PoseIndex
from oscd_core.synthetic import load_manifest
from storage import CampaignStore
torch.set_num_threads(1)
store, site_dir, k, tag = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
ov = parse_assignments(sys.argv[5:])
m = load_manifest(site_dir)
rk = site_dir / m["rounds"][k - 1]["dir"]
site = CampaignStore(store).site("bench-site")
view = site.view(round=k - 1)
g = site.reference_splat(round=k - 1 if tag == "stored" else 0)
arrays, _ = view.pose_index()
index = PoseIndex.from_arrays(arrays)
model = read_colmap_model(rk / "inference_scene" / "sparse_gt")
poses = {Path(n).stem: c for n, c in model.cameras.items()}
cfg = ChangeConfig.preset("cpu", ov) if ov else ChangeConfig.preset("cpu")
su = {"ref": g, "index": index, "poses": poses, "cfg": cfg,
      "frames": list(frames_from_folder(rk / "inference_scene" / "images", next(iter(poses.values()))))}
gt = load_gt_masks(rk / "gt_mask")
det, on = online_round(su)
seg = det.state.segments
print("segments", None if seg is None else (int(seg.max()) + 1, round(float((seg >= 0).mean()), 3)), "gaussians", len(g.means))
ref = refine(det.state, progress=None)
print(tag, "online", round(scores(on, gt)["f1"], 4), "refined", round(scores(ref, gt)["f1"], 4), {a: round(b, 4) for a, b in round_errors(ref, gt).items() if b is not None})
changes = [c for c in m["changes"] if c["round"] == k]
for c in changes:
    tp = n = tpo = 0
    for stem, gm in gt.items():
        h = changes_hull(poses[stem], [c]) & gm
        n += h.sum(); tp += (h & ref[stem]).sum(); tpo += (h & on[stem]).sum()
    print(f"  {c['kind']:8s} {c['object_name']:10s} subtle={c['subtle']!s:5s} {c['params'].get('mode',''):9s} GT px {n:7d} recall online {tpo/max(n,1):.3f} refined {tp/max(n,1):.3f}")
