"""Round 2 of the demo site against round 1's exported splat (`oscd export demo-site OUT.ply --round 1`),
GT poses, the demo's change settings (cpu preset, min_inliers 20, 300 refinement steps) with each set
of overrides: online / refined F1 and the stale-change rate. usage: demo_round2.py SPLAT.ply SITE 'k=v,…'…"""
import os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-26/scripts"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from common import online_round
from screen import parse
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import frames_from_folder, refine
from oscd_core.eval.detect import scores
from oscd_core.eval.campaign import stale_change_rate, stale_regions
from oscd_core.gaussians import Gaussians
from oscd_core.io import load_gt_masks, read_colmap_model

ply, site = Path(sys.argv[1]), Path(sys.argv[2])
rd = site / "round_002"
poses = {Path(n).stem: c for n, c in read_colmap_model(rd / "inference_scene" / "sparse_gt").cameras.items()}
su = {"ref": Gaussians.load_ply(ply), "index": None, "poses": poses,
      "frames": list(frames_from_folder(rd / "inference_scene" / "images", next(iter(poses.values()))))}
gt = load_gt_masks(rd / "gt_mask")
stale = stale_regions(site, 2)
for tag in sys.argv[3:]:
    su["cfg"] = ChangeConfig.preset("cpu", {"pose.min_inliers": 20, **parse(tag)})
    det, on = online_round(su)
    ref = refine(det.state, 300, progress=None)
    print(tag or "default", "online", round(scores(on, gt)["f1"], 4), "refined", round(scores(ref, gt)["f1"], 4),
          "stale", round(stale_change_rate(ref, stale), 4), flush=True)
