"""Refined F1 against the refinement's budget: per scene (`../../2026-12-23c/scripts/common.scene_setup`:
cached reference, GT poses and masks) one online round (sequential, the `cpu` preset + OVERRIDES), then
refinement in chunks on the same state, the masks scored after each chunk's cumulative budget in $STEPS
(steps per view, default 0,5,10,25,50,100); per frame F1 of the online masks and of each budget's.
Usage: refine_curve.py OUT.json SCENE_DIR... (env OVERRIDES="k=v;k=v")"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import scene_setup            # noqa: E402
from pathlib import Path

import numpy as np

from oscd_core.change.fusion import optimise
from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.config import apply_overrides, parse_assignments
from oscd_core.eval.detect import scores

out = Path(sys.argv[1])
steps = [int(x) for x in os.environ.get("STEPS", "0,5,10,25,50,100").split(",")]
ov = parse_assignments([a for a in os.environ.get("OVERRIDES", "").split(";") if a])
rows = json.loads(out.read_text())["scenes"] if out.exists() else {}


def per_frame(masks, gt):
    f = {}
    for k, m in masks.items():
        g = gt[k]
        tp, fp, fn = int((m & g).sum()), int((m & ~g).sum()), int((~m & g).sum())
        f[k] = 2 * tp / max(1, 2 * tp + fp + fn)
    return f


for scene in map(Path, sys.argv[2:]):
    su = scene_setup(scene)
    cfg = apply_overrides(su["cfg"], ov)
    det = OnlineDetector(su["ref"], su["index"], cfg)
    online = {r.name: r.mask for r in detect_online(su["ref"], su["index"], su["frames"], cfg, detector=det,
                                                    poses=su["poses"], progress=False, sequential=True)}
    gt = su["gt"]
    row = {"online": scores(online, gt)["f1"], "online_frames": per_frame(online, gt), "budgets": {}}
    done = 0
    for k in steps:
        optimise(det.state, (k - done) * len(det.state.views))
        done = k
        m = det.state.masks()
        sc = scores(m, gt)
        row["budgets"][k] = {"f1": sc["f1"], "precision": sc.get("precision"), "recall": sc.get("recall"),
                             "frames": per_frame(m, gt)}
    rows[scene.name] = row
    print(scene.name, "online", round(row["online"], 4), {k: round(b["f1"], 4) for k, b in row["budgets"].items()},
          flush=True)
    out.write_text(json.dumps({"steps": steps, "overrides": os.environ.get("OVERRIDES", ""), "scenes": rows}, indent=1))
