"""MV3DCD's F1 (per-image mean, as `oscd bench detect` scores) on GT poses, beside the fused masks of the same
round (completed, the `cpu` preset), for scenes where the two are compared on GT poses.
usage: mv3dcd_gt.py OUT.json SCENE[:CACHE_ROOT] …"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pathlib import Path  # noqa: E402

from fill_screen import each_scene, online_round, scene_setup  # noqa: E402

from oscd_core.change import baselines  # noqa: E402
from oscd_core.change.online import refine  # noqa: E402
from oscd_core.eval.detect import scores  # noqa: E402

for key, spec, rows in each_scene(Path(sys.argv[1]), sys.argv[2:]):
    scene, _, root = spec.partition(":")
    su = scene_setup(Path(scene), Path(root) if root else None)
    det, on = online_round(su, keep_views=True)
    views = list(det.state.views)
    mv = baselines.mv3dcd_masks(det.gaussians, views, det.cues, su["cfg"], images=det.images, renders=det.renders)
    ref = refine(det.state, progress=None)
    gt = su["gt"]
    rows[key] = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"], "mv3dcd": scores(mv, gt)["f1"]}
    print(key, {k: round(v, 4) for k, v in rows[key].items()}, flush=True)
