"""The tests' tiny site (seed 1) and its distractor-only round against the tests' fixture reference (500
iterations at 160 px, cached in REF_DIR), one online round each, fused again (`replay_online`) at n_iter
4 / 8 / 12 / 16, each refined with 10 steps a view and with 26 − n_iter: pixels flagged online / refined,
pairwise's, and the change round's F1.

    python tiny_niter.py REF_DIR
"""
import os
import sys
from pathlib import Path
import numpy as np, torch
from oscd_core.change import SceneLayout, inference_camera
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder, refine, replay_online
from oscd_core.change.baselines import pairwise_masks
from oscd_core.io import load_gt_masks
from oscd_core.eval.detect import scores
torch.set_num_threads(1)
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import tiny_sites  # noqa: E402

site, dis, ref, index = tiny_sites(Path(sys.argv[1]))
for s in (dis, site):
    lay = SceneLayout.from_dir(s)
    cfg = ChangeConfig.preset("cpu")
    det = OnlineDetector(ref, index, cfg, keep_views=True)
    frames = frames_from_folder(lay.inference_images, inference_camera(lay, ref.cameras))
    res = list(detect_online(ref, index, frames, cfg, detector=det, progress=False))
    gt = load_gt_masks(lay.gt_masks)
    pw = pairwise_masks(det.cues)
    print(s.name, "pairwise flagged", f"{np.mean([m.mean() for m in pw.values()]):.4f}", "F1", f"{scores(pw, gt)['f1']:.4f}" if any(m.any() for m in gt.values()) else "")
    for n in (4, 8, 12, 16):
        on, _, st = replay_online(det.gaussians, det.state.views, cfg, n_iter=n, segments=det.state.segments)
        for r in sorted({10, 26 - n}):
            s2 = st.fork()
            rf = refine(s2, r * len(st.views), progress=None)
            fo = np.mean([m.mean() for m in on.values()]); fr = np.mean([m.mean() for m in rf.values()])
            f1 = (f"F1 {scores(on, gt)['f1']:.4f} / {scores(rf, gt)['f1']:.4f}" if any(m.any() for m in gt.values()) else "")
            print(f"  n{n}/r{r}: flagged {fo:.4f} / {fr:.4f} {f1}", flush=True)
