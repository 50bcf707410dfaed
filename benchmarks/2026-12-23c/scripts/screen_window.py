"""Issue 13 screen: online past-frame draws from the last K views (a sliding window) instead of
uniformly over all past views (GT poses, `cpu` preset); online and refined F1."""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # common.py
from common import scene_setup
import json, sys
from pathlib import Path
import torch
from oscd_core.change import fusion
from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.eval.detect import scores
torch.set_num_threads(1)
out_path = Path(sys.argv[1]); scenes = sys.argv[2:]
rows = json.loads(out_path.read_text())["scenes"] if out_path.exists() else {}
orig = fusion.sample_online_view
WINDOW = [0]
def windowed(state, k=None):
    k = len(state.views) - 1 if k is None else k
    K = WINDOW[0]
    if K <= 0:
        return orig(state, k)
    if state.rng.random() < state.config.current_frame_prob:
        return k
    lo = max(0, k - K + 1)
    return int(state.rng.integers(lo, k + 1))
fusion.sample_online_view = windowed
for scene in scenes:
    scene = Path(scene)
    if scene.name in rows:
        continue
    su = scene_setup(scene)
    cfg, ref, index, gt, poses, frames = (su[k] for k in ("cfg", "ref", "index", "gt", "poses", "frames"))
    res = {}
    for K in (0, 4, 8, 12):
        WINDOW[0] = K
        det = OnlineDetector(ref, index, cfg)
        A = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses, progress=False, sequential=True)}
        res[f"K{K}_online"] = scores(A, gt)["f1"]
        res[f"K{K}_refined"] = scores(det.refine(), gt)["f1"]
    rows[scene.name] = res
    print(scene.name, {k: round(v, 4) for k, v in res.items()}, flush=True)
    out_path.write_text(json.dumps({"scenes": rows}, indent=1))
