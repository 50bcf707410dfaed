"""Per-frame F1 / precision / recall of online, refined, pairwise and MV3DCD masks on one scene,
GT poses, the `cpu` preset: where a baseline beats the fused masks, frame by frame.
usage: per_frame.py SCENE CACHE OUT.json [MASKS.npz]   (CACHE: where the scene's reference is cached)"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path

import numpy as np

from common import online_round, scene_setup
from oscd_core.change import baselines
from oscd_core.change.online import refine
from oscd_core.metrics import evaluate_masks

scene, cache, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
su = scene_setup(scene, cache)
cfg, gt = su["cfg"], su["gt"]
det, online = online_round(su, keep_views=True)
methods = {"online": online,
           "pairwise": baselines.pairwise_masks(det.cues, cfg.baselines),
           "mv3dcd": baselines.mv3dcd_masks(det.gaussians, list(det.state.views), det.cues, cfg, images=det.images,
                                            renders=det.renders)}
methods["refined"] = refine(det.state, progress=None)
rows = {}
for name, masks in methods.items():
    ev = evaluate_masks(masks, gt)
    rows[name] = {"f1": ev["f1"], "per_image": ev["per_image"]}
print(" ".join(f"{k} {v['f1']:.4f}" for k, v in rows.items()))
for n in sorted(gt):
    print(n, f"gt {gt[n].mean():.3f}", " ".join(f"{k} {rows[k]['per_image'][n]['f1']:.3f}" for k in rows))
out.write_text(json.dumps({"scene": scene.name, "methods": rows}, indent=1, default=float))
if len(sys.argv) > 4:   # also every mask, cue, frame and render (npz) for a look
    np.savez_compressed(sys.argv[4], **{f"{k}/{n}": np.asarray(m) for k, ms in methods.items() for n, m in ms.items()},
                        **{f"cue/{n}": c.combined.numpy() for n, c in det.cues.items()},
                        **{f"image/{n}": det.images[n] for n in det.images}, **{f"render/{n}": det.renders[n] for n in det.renders},
                        **{f"gt/{n}": gt[n] for n in gt})
