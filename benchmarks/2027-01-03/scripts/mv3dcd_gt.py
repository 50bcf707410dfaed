"""MV3DCD's F1 (per-image mean, as `oscd bench detect` scores) on GT poses, beside the fused masks of the same
round (completed, the `cpu` preset), for scenes where the two are compared on GT poses.
usage: mv3dcd_gt.py OUT.json SCENE[:CACHE_ROOT] …"""
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pathlib import Path  # noqa: E402

from common import online_round, scene_setup  # noqa: E402
from fill_screen import scene_key  # noqa: E402

from oscd_core.change import baselines  # noqa: E402
from oscd_core.change.online import refine  # noqa: E402
from oscd_core.eval.detect import scores  # noqa: E402

out = Path(sys.argv[1])
rows = json.loads(out.read_text()) if out.exists() else {}
for spec in sys.argv[2:]:
    key = scene_key(spec)
    if key in rows:
        continue
    scene, _, root = spec.partition(":")
    su = scene_setup(Path(scene), Path(root) if root else None)
    det, on = online_round(su, keep_views=True)
    views = list(det.state.views)
    mv = baselines.mv3dcd_masks(det.gaussians, views, det.cues, su["cfg"], images=det.images, renders=det.renders)
    ref = refine(det.state, progress=None)
    gt = su["gt"]
    rows[key] = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"], "mv3dcd": scores(mv, gt)["f1"]}
    print(key, {k: round(v, 4) for k, v in rows[key].items()}, flush=True)
    out.write_text(json.dumps(rows, indent=1))
