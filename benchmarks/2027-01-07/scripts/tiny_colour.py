"""The tests' tiny site (seed 1) and its distractor-only round against the tests' fixture reference (500
iterations at 160 px, cached in REF_DIR), one online round and the preset's refinement per variant: pixels
flagged online / refined, pairwise's, and the change round's F1 (online / refined / pairwise).

    python tiny_colour.py REF_DIR NAME=SECTION.KEY=VALUE,... ...   (NAME=: the preset)
"""
import os
import sys
from pathlib import Path
import numpy as np, torch
from oscd_core.change import SceneLayout, inference_camera
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder
from oscd_core.change.baselines import pairwise_masks
from oscd_core.config import parse_assignments
from oscd_core.io import load_gt_masks
from oscd_core.eval.detect import scores
torch.set_num_threads(1)
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import tiny_sites  # noqa: E402

site, dis, ref, index = tiny_sites(Path(sys.argv[1]))
for arg in sys.argv[2:]:
    name, _, sets = arg.partition("=")
    cfg = ChangeConfig.preset("cpu", parse_assignments([s for s in sets.split(",") if s]))
    for s in (dis, site):
        lay = SceneLayout.from_dir(s)
        det = OnlineDetector(ref, index, cfg, keep_views=True)
        frames = frames_from_folder(lay.inference_images, inference_camera(lay, ref.cameras))
        res = list(detect_online(ref, index, frames, cfg, detector=det, progress=False))
        on = {r.name: r.mask for r in res if r.ok}
        rf = det.refine()
        pw = pairwise_masks(det.cues)
        gt = load_gt_masks(lay.gt_masks)
        fl = lambda ms: f"{100 * np.mean([m.mean() for m in ms.values()]):.2f} %"  # noqa: E731
        f1 = (f" F1 {scores(on, gt)['f1']:.4f} / {scores(rf, gt)['f1']:.4f} / {scores(pw, gt)['f1']:.4f}"
              if any(m.any() for m in gt.values()) else "")
        print(f"{name:10s} {s.name:34s} flagged online {fl(on)} refined {fl(rf)} pairwise {fl(pw)}{f1}", flush=True)
