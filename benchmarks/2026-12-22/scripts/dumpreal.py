"""Dump online/refined masks, cues, images, renders and GT of one dev scene (GT poses, cpu preset)."""
import sys, time, pickle
from pathlib import Path
import numpy as np, torch
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder
from oscd_core.eval.detect import scores
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.recon.reference import build_reference
from oscd_core.change.scene import SceneLayout
from oscd_core.synthetic import dev_suite
torch.set_num_threads(1)
name = sys.argv[1]
scene = Path(f"/work/cache/real/lund_{name}")
t0 = time.time()
layout = SceneLayout.from_dir(scene, use_gt_poses=True)
cfg = ChangeConfig.preset("cpu")
from oscd_core.eval.detect import train_config
ref, index = build_reference(layout.reference_images, Path("/work/cache/real_refs") / scene.name,
                             layout.reference_model, pose=cfg.pose, progress=False, train=train_config("cpu", 700))
gt = load_gt_masks(layout.gt_masks)
model = read_colmap_model(Path(scene) / "inference_scene" / "sparse_gt")
poses = {Path(n).stem: c for n, c in model.cameras.items()}
cam0 = next(iter(poses.values()))
frames = list(frames_from_folder(layout.inference_images, cam0))
det = OnlineDetector(ref, index, cfg, keep_views=True)
online = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses, progress=False)}
d_online = det.state.d.clone() if hasattr(det.state, "d") else None
refined = det.refine()
print(name, "online", scores(online, gt)["f1"], "refined", scores(refined, gt)["f1"], f"{time.time()-t0:.0f}s")
out = {"online": online, "refined": refined, "gt": gt,
       "cue": {n: c.combined.reshape(c.combined.shape[-2:]).numpy() if hasattr(c.combined, 'numpy') else c.combined for n, c in det.cues.items()},
       "image": det.images, "render": det.renders,
       "m": {n: det.state.change_map(i).reshape(det.state.views[i].height, det.state.views[i].width).numpy() for i, n in enumerate(det.state.names)},
       "alpha": {n: det.state.reference_alpha(i).reshape(det.state.views[i].height, det.state.views[i].width).numpy() for i, n in enumerate(det.state.names)}}
pickle.dump(out, open(f"/work/exp/s18/dump_{name}.pkl", "wb"))
