"""usage: round_against_update.py SPLAT.ply SITE ROUND OVERRIDES… ("" = the default): one round of a
campaign site against an updated splat (an exported PLY), GT poses, the `cpu` preset + each set of
overrides (`screen.parse`): online / refined F1 and the share flagged online."""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from common import online_round
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import frames_from_folder, refine
from oscd_core.eval.detect import scores
from oscd_core.gaussians import Gaussians
from oscd_core.io import load_gt_masks, read_colmap_model
from screen import parse

ply, site, rnd = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
rd = site / f"round_{rnd:03d}"
poses = {Path(n).stem: c for n, c in read_colmap_model(rd / "inference_scene" / "sparse_gt").cameras.items()}
su = {"ref": Gaussians.load_ply(ply), "index": None, "poses": poses,
      "frames": list(frames_from_folder(rd / "inference_scene" / "images", next(iter(poses.values()))))}
gt = load_gt_masks(rd / "gt_mask")
for tag in sys.argv[4:]:
    su["cfg"] = ChangeConfig.preset("cpu", parse(tag))
    det, on = online_round(su)
    ref = refine(det.state, progress=None)
    print(tag or "default", "online", round(scores(on, gt)["f1"], 4), "refined", round(scores(ref, gt)["f1"], 4),
          "flagged", round(float(np.mean([m.mean() for m in on.values()])), 4), flush=True)
