"""Localisation of a scene's frames against its cached reference's pose index, per PoseConfig variant:
frames that fail (with their inliers), camera-centre and rotation errors against the GT poses (median,
max), the fewest inliers, the median ms of retrieval + PnP. Appends a row per variant to OUT.
usage: pose_try.py SCENE CACHE OUT.jsonl 'key=value,...' ...   ('' = the defaults; lund_door sites: 700 iterations)"""
import sys, json
from pathlib import Path
import numpy as np, torch; torch.set_num_threads(1)
from oscd_core.change.config import ChangeConfig
from oscd_core.change.scene import SceneLayout
from oscd_core.eval.detect import train_config, inference_camera
from oscd_core.recon.reference import build_reference
from oscd_core.change.online import frames_from_folder
from oscd_core.io import read_colmap_model
from oscd_core.pose import Localiser
scene = Path(sys.argv[1]); cache = Path(sys.argv[2]); out_path = Path(sys.argv[3]); iters = None if "lund" not in scene.name else 700
cfg = ChangeConfig.preset("cpu")
layout = SceneLayout.from_dir(scene, use_gt_poses=True)
ref, index = build_reference(layout.reference_images, cache / scene.name, layout.reference_model, train=train_config("cpu", iters), pose=cfg.pose, progress=False)
intr = inference_camera(layout, ref.cameras)
gtm = read_colmap_model(scene / "inference_scene" / "sparse_gt")
gtp = {Path(n).stem: c for n, c in gtm.cameras.items()}
frames = list(frames_from_folder(layout.inference_images, intr))
for var in sys.argv[4:]:
    over = {k: (float(v) if "." in v else int(v)) for k, v in (kv.split("=") for kv in var.split(",") if kv)}
    pc = cfg.pose.model_copy(update=over)
    loc = Localiser(index, pc)
    fails, errs, inl, ms = [], [], [], []
    for f in frames:
        r = loc.localise(f.image, f.camera)
        ms.append(r.timings_ms["retrieval"] + r.timings_ms["pose"])
        if r.status != "ok":
            fails.append((f.name, r.inliers)); continue
        g = gtp[f.name]
        Ra, ta = np.asarray(r.camera.R), np.asarray(r.camera.t); Rg, tg = np.asarray(g.R), np.asarray(g.t)
        ca, cg = -Ra.T @ ta, -Rg.T @ tg
        ang = np.degrees(np.arccos(np.clip((np.trace(Ra @ Rg.T) - 1) / 2, -1, 1)))
        errs.append((np.linalg.norm(ca - cg), ang)); inl.append(r.inliers)
    e = np.array(errs)
    out = {"scene": scene.name, "variant": var or "default", "fails": fails, "pos_med": float(np.median(e[:, 0])), "pos_max": float(e[:, 0].max()), "rot_med": float(np.median(e[:, 1])), "rot_max": float(e[:, 1].max()), "min_inliers": int(min(inl)), "ms": float(np.median(ms))}
    with open(out_path, "a") as fh: fh.write(json.dumps(out) + "\n")
    print(scene.name, var or "default", "%.1f ms" % np.median(ms), "fails", fails, "median pos err %.4f max %.4f, rot med %.3f max %.3f deg, min inliers %d" % (np.median(e[:, 0]), e[:, 0].max(), np.median(e[:, 1]), e[:, 1].max(), min(inl)), flush=True)
