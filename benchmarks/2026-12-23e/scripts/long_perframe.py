"""Per-frame online P/R/F1 and pairwise P/R/F1 along the 1000-frame s15 round (GT poses, cpu preset)."""
import sys, json
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder
from oscd_core.change.config import ChangeConfig
from oscd_core.change.scene import SceneLayout
from oscd_core.recon.reference import build_reference
from oscd_core.io import load_gt_masks, read_colmap_model
site = Path(sys.argv[1]); out = Path(sys.argv[2])
cfg = ChangeConfig.preset("cpu", {"keep_cues": True})
layout = SceneLayout.from_dir(site, use_gt_poses=True)
ref, index = build_reference(layout.reference_images, Path("/work/cache/bench_update/bench_outdoor_360_s15"), layout.reference_model,
                             train="cpu", pose=cfg.pose, progress=False)
gt = load_gt_masks(layout.gt_masks)
model = read_colmap_model(site / "inference_scene" / "sparse_gt")
poses = {Path(n).stem: c for n, c in model.cameras.items()}
frames = frames_from_folder(layout.inference_images, next(iter(poses.values())))
det = OnlineDetector(ref, index, cfg)
rows = []
def cnt(m, g): return [int((m & g).sum()), int((m & ~g).sum()), int((~m & g).sum())]
for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses, progress=False, sequential=True):
    g = gt[r.name].astype(bool)
    comb = r.cues["combined"] if isinstance(r.cues, dict) else r.cues.combined
    comb = np.asarray(comb).reshape(g.shape)
    pw = comb > cfg.baselines.pairwise_threshold
    rows.append({"name": r.name, "online": cnt(r.mask, g), "pairwise": cnt(pw, g), "gt": int(g.sum())})
    r.cues = None
    if len(rows) % 100 == 0:
        print(len(rows), flush=True)
out.write_text(json.dumps(rows))
