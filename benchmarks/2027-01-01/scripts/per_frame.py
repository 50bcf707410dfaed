"""Per-frame F1 / precision / recall of online, refined, pairwise and MV3DCD masks on one scene,
GT poses, the `cpu` preset (+ overrides): where a baseline beats the fused masks, frame by frame.
usage: per_frame.py SCENE CACHE OUT.json ['section.key=value,...'] [MASKS.npz]"""
import json, sys
from pathlib import Path

import numpy as np
import torch

from oscd_core.change import baselines
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder, refine
from oscd_core.change.scene import SceneLayout
from oscd_core.eval.detect import train_config
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.metrics import evaluate_masks
from oscd_core.recon.reference import build_reference

torch.set_num_threads(1)
scene, cache, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
over = dict(kv.split("=") for kv in sys.argv[4].split(",")) if len(sys.argv) > 4 and sys.argv[4] else {}
over = {k: (float(v) if v.replace(".", "", 1).replace("-", "", 1).isdigit() else v) for k, v in over.items()}
cfg = ChangeConfig.preset("cpu", over)
layout = SceneLayout.from_dir(scene, use_gt_poses=True)
ref, index = build_reference(layout.reference_images, cache / scene.name, layout.reference_model, train=train_config("cpu"),
                             pose=cfg.pose, progress=False)
gt = load_gt_masks(layout.gt_masks)
model = read_colmap_model(scene / "inference_scene" / "sparse_gt")
poses = {Path(n).stem: c for n, c in model.cameras.items()}
frames = list(frames_from_folder(layout.inference_images, next(iter(poses.values()))))
det = OnlineDetector(ref, index, cfg, keep_views=True)
online = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses, progress=False,
                                                 sequential=True)}
views = list(det.state.views)
state0 = det.state.fork()
methods = {"online": online,
           "pairwise": baselines.pairwise_masks(det.cues, cfg.baselines),
           "mv3dcd": baselines.mv3dcd_masks(det.gaussians, views, det.cues, cfg, images=det.images, renders=det.renders)}
methods["refined"] = refine(det.state, progress=None)
rows = {}
for name, masks in methods.items():
    ev = evaluate_masks(masks, gt)
    rows[name] = {"f1": ev["f1"], "per_image": ev["per_image"]}
print(" ".join(f"{k} {v['f1']:.4f}" for k, v in rows.items()))
for n in sorted(gt):
    print(n, f"gt {gt[n].mean():.3f}", " ".join(f"{k} {rows[k]['per_image'][n]['f1']:.3f}" for k in rows))
out.write_text(json.dumps({"scene": scene.name, "overrides": over, "methods": rows}, indent=1, default=float))
if len(sys.argv) > 5:   # also every mask, cue, frame and render (npz) for a look
    np.savez_compressed(sys.argv[5], **{f"{k}/{n}": np.asarray(m) for k, ms in methods.items() for n, m in ms.items()},
                        **{f"cue/{n}": c.combined.numpy() for n, c in det.cues.items()},
                        **{f"image/{n}": det.images[n] for n in det.images}, **{f"render/{n}": det.renders[n] for n in det.renders},
                        **{f"gt/{n}": gt[n] for n in gt})
