"""One scene's online round (GT poses, the `cpu` preset) fused again at 4 / 8 / 16 steps a frame:
F1, precision, recall, false-positive and missed pixels.

    python diag_niter.py SCENE[:CACHE_ROOT]
"""
import sys
sys.path.insert(0, __import__("os").path.join(__import__("os").path.dirname(__import__("os").path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from common import online_round, scene_setup
from oscd_core.change.online import replay_online
from oscd_core.eval.detect import scores
spec = sys.argv[1]; scene, _, root = spec.partition(":")
su = scene_setup(Path(scene), Path(root) if root else None)
det, _ = online_round(su)
gt = su["gt"]
def pr(masks):
    tp = fp = fn = 0
    for n, m in masks.items():
        g = gt[n]; tp += (m & g).sum(); fp += (m & ~g).sum(); fn += (~m & g).sum()
    return tp / (tp + fp), tp / (tp + fn), fp, fn
for n in (4, 8, 16):
    on, _, st = replay_online(su["ref"].gaussians, det.state.views, su["cfg"], n_iter=n, segments=det.state.segments)
    p, r, fp, fn = pr(on)
    # per-frame F1 of the first / second half of the round
    print(f"n{n}: F1 {scores(on, gt)['f1']:.4f} P {p:.4f} R {r:.4f} FP {fp} FN {fn}")
