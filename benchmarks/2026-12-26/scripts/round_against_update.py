"""usage: round_against_update.py SPLAT.ply SITE ROUND OVERRIDES… ("" = the default). Round 2 of the s15 campaign site against round 1's updated splat (exported PLY), GT poses, the cpu
preset with and without the colour cue: online / refined F1."""
import sys
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from oscd_core.gaussians import Gaussians
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder, refine
from oscd_core.eval.detect import scores
from oscd_core.io import load_gt_masks, read_colmap_model
ply, site, rnd = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
g = Gaussians.load_ply(ply)
rd = site / f"round_{int(rnd):03d}"
model = read_colmap_model(rd / "inference_scene" / "sparse_gt")
poses = {Path(n).stem: c for n, c in model.cameras.items()}
gt = load_gt_masks(rd / "gt_mask")
for tag in sys.argv[4:]:
    ov = dict(kv.split("=") for kv in tag.split(",") if kv)
    ov = {k: (float(v) if v.replace(".", "", 1).isdigit() else v) for k, v in ov.items()}
    cfg = ChangeConfig.preset("cpu", ov)
    det = OnlineDetector(g, None, cfg)
    frames = list(frames_from_folder(rd / "inference_scene" / "images", next(iter(poses.values()))))
    on = {r.name: r.mask for r in detect_online(g, None, frames, cfg, detector=det, poses=poses, progress=False, sequential=True)}
    ref = refine(det.state, progress=None)
    print(tag or "default", "online", round(scores(on, gt)["f1"], 4), "refined", round(scores(ref, gt)["f1"], 4),
          "flagged", round(float(np.mean([m.mean() for m in on.values()])), 4), flush=True)
