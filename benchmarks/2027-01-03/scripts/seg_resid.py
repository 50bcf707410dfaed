"""Per segment (1.5 in 3.0): the survey's own residual (mean |R_ref − survey image| over the pixels the
segment dominates in the survey views) against the scene's median, and the segment's refined vote and GT."""
import os
import sys, tempfile
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np, torch
from oscd_core.io import read_image
from oscd_core.change.segments import SegmentVotes, pixel_segments, reference_segments
from oscd_core.change.online import refine

def survey_residual(det, seg):
    n = int(seg.max()) + 1
    num, den, all_r = np.zeros(n), np.zeros(n), []
    for name, cam in det.reference.cameras.items():
        img = read_image(det.reference.images[name])
        if img.shape[:2] != (cam.height, cam.width):
            import cv2
            img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        rgb, view = det.render_reference(cam, 3e-3)
        r = np.abs(rgb - img).mean(2).reshape(-1)
        lab = pixel_segments(view, seg)
        s = lab >= 0
        num += np.bincount(lab[s], weights=r[s], minlength=n); den += np.bincount(lab[s], minlength=n)
        all_r.append(r)
    return num / np.maximum(den, 1), float(np.median(np.concatenate(all_r))), float(np.mean(np.concatenate(all_r)))

def report(name, det, st, masks, gt, seg):
    res, med, mean = survey_residual(det, seg)
    n = int(seg.max()) + 1
    votes, g = SegmentVotes(n), np.zeros(n)
    for i, v in enumerate(st.views):
        lab = pixel_segments(v, seg); votes.add(lab, masks[v.name])
        if gt is not None:
            gg = (gt[v.name] > 0).reshape(-1); s = lab >= 0
            g += np.bincount(lab[s & gg], minlength=n)
    share = votes.flagged / np.maximum(votes.total, 1)
    print(name, f"survey residual median {med:.3f} mean {mean:.3f}")
    for k in np.argsort(-votes.total):
        if votes.total[k]:
            print(f"   seg {k}: px {votes.total[k]}, vote {share[k]:.2f}, GT {g[k] / votes.total[k]:.2f}, survey residual {res[k]:.3f} ({res[k] / mean:.2f}x mean)")

if sys.argv[1] == "tiny":
    from oscd_core.change import ChangeConfig, OnlineDetector, SceneLayout, detect_online, frames_from_folder, inference_camera
    from oscd_core.pose import PoseConfig
    from oscd_core.recon.reference import build_reference
    from oscd_core.recon.train import TrainConfig
    from oscd_core.synthetic import cached_site, get_preset
    torch.set_num_threads(1)
    site = cached_site("tiny", 1); base = get_preset("tiny")
    dis = cached_site(base.model_copy(update={"name": "tiny_indoor_ff_distractors_only",
                                              "changes": base.changes.model_copy(update={"n_changes": (0, 0)})}), 1)
    tc = TrainConfig.preset("test", iterations=500, max_side=160, holdout_every=0, init_scale=0.5)
    lay = SceneLayout.from_dir(site)
    ref, index = build_reference(lay.reference_images, tempfile.mkdtemp(), lay.reference_model, train=tc, pose=PoseConfig.preset("cpu"), progress=False)
    for s in (site, dis):
        cfg = ChangeConfig.preset("cpu", {"fusion.segment_fill": None}); lay = SceneLayout.from_dir(s)
        det = OnlineDetector(ref, index, cfg)
        list(detect_online(ref, index, frames_from_folder(lay.inference_images, inference_camera(lay, ref.cameras)), cfg, detector=det, progress=False))
        masks = refine(det.state, progress=None)
        from oscd_core.io import load_gt_masks
        report(s.name, det, det.state, masks, load_gt_masks(lay.gt_masks) if s == site else None,
               reference_segments(ref.gaussians, list(ref.cameras.values()), 1.5, 3.0))
else:
    from common import online_round, scene_setup
    for spec in sys.argv[1:]:
        scene, _, root = spec.partition(":")
        su = scene_setup(Path(scene), Path(root) if root else None)
        det, _ = online_round(su)
        refine(det.state, progress=None)
        masks = det.state.refined_masks(whole_segments=False)
        report(Path(scene).name, det, det.state, {k: m for k, m in masks.items()}, su["gt"],
               reference_segments(su["ref"].gaussians, list(su["ref"].cameras.values()), 1.5, 3.0))
