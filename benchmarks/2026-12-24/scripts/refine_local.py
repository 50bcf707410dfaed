"""Refined masks with a per-view finish: after the round's refinement (the `cpu` preset's budget), view i's
mask is taken from a fork of the state after n more steps drawn as the online loop draws them for its
newest frame (view i with probability 1/3, else uniform over all views; `local_online`) or at view i only
(`local_only`). Per scene (`../../2026-12-23c/scripts/common.scene_setup`, GT poses) the online, refined
and finished F1. Usage: refine_local.py OUT.json SCENE_DIR... (env NS="2,5,16")"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import scene_setup            # noqa: E402
from pathlib import Path

import numpy as np

from oscd_core.change.fusion import fusion_step
from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.eval.detect import scores

out = Path(sys.argv[1])
ns = [int(x) for x in os.environ.get("NS", "2,5,16").split(",")]
rows = json.loads(out.read_text())["scenes"] if out.exists() else {}
for scene in map(Path, sys.argv[2:]):
    su = scene_setup(scene)
    cfg, gt = su["cfg"], su["gt"]
    det = OnlineDetector(su["ref"], su["index"], cfg)
    online = {r.name: r.mask for r in detect_online(su["ref"], su["index"], su["frames"], cfg, detector=det,
                                                    poses=su["poses"], progress=False, sequential=True)}
    refined = det.refine()
    row = {"online": scores(online, gt)["f1"], "refined": scores(refined, gt)["f1"]}
    st = det.state
    K = len(st.views)
    for n in ns:
        for mode in ("local_online", "local_only"):
            rng = np.random.default_rng(7)
            masks = {}
            for i, v in enumerate(st.views):
                f = st.fork()
                for _ in range(n):
                    j = i if mode == "local_only" or rng.random() < cfg.fusion.current_frame_prob else int(rng.integers(0, K))
                    fusion_step(f, j)
                masks[v.name] = f.mask(i)
            row[f"{mode}_{n}"] = scores(masks, gt)["f1"]
    rows[scene.name] = row
    print(scene.name, {k: round(x, 4) for k, x in row.items()}, flush=True)
    out.write_text(json.dumps({"ns": ns, "scenes": rows}, indent=1))
