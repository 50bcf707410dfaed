"""Screen of the fusion budget: one online round per scene (GT poses, the `cpu` preset), its prepared
views fused again (`online.replay_online`) with n_iter steps a frame, each state then refined with a
per-view budget; F1 of the online and refined masks (both completed, as the preset does).

    python niter_screen.py OUT.json [fusion.KEY=VALUE ...] SCENE[:CACHE_ROOT] ...

`fusion.KEY=VALUE` (JSON values): settings of the `cpu` preset for the whole round (e.g. fusion.refine_lobe=true).

Keys per scene: "n{n_iter}/r{steps per view}" -> {"online", "refined", "flagged_online", "flagged_refined",
"fusion_s"}; the refinement budgets screened per n_iter are 10 (the preset's) and 26 − n_iter (the
preset's total of 16 + 10 steps per view, whatever the online share).
"""
import copy
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2027-01-03/scripts"))
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from common import online_round, scene_setup  # noqa: E402
from fill_screen import each_scene  # noqa: E402

from oscd_core.change.config import ChangeConfig  # noqa: E402
from oscd_core.change.online import refine, replay_online  # noqa: E402
from oscd_core.eval.detect import scores  # noqa: E402

N_ITERS = (4, 8, 16)


def flagged(masks):
    return float(np.mean([m.mean() for m in masks.values()]))


def main():
    out = Path(sys.argv[1])
    sets = [a for a in sys.argv[2:] if a.startswith("fusion.") and "=" in a]
    overrides = {k: json.loads(v) for k, v in (a.split("=", 1) for a in sets)}
    for key, spec, rows in each_scene(out, sys.argv[2 + len(sets):]):
        t0 = time.time()
        scene, _, root = spec.partition(":")
        su = scene_setup(Path(scene), Path(root) if root else None)
        if overrides:
            su["cfg"] = ChangeConfig.preset("cpu", overrides)
        det, _ = online_round(su)
        views, seg, gt = det.state.views, det.state.segments, su["gt"]
        row = {}
        for n in N_ITERS:
            on, fuse_s, st = replay_online(su["ref"].gaussians, views, su["cfg"], n_iter=n, segments=seg)
            for r in sorted({10, 26 - n}):
                s = copy.deepcopy(st)
                ref = refine(s, r * len(views), progress=None)
                row[f"n{n}/r{r}"] = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"],
                                     "flagged_online": flagged(on), "flagged_refined": flagged(ref),
                                     "fusion_s": fuse_s}
        rows[key] = row
        print(key, f"{time.time() - t0:.0f}s", {k: f"{v['online']:.4f}/{v['refined']:.4f}" for k, v in row.items()},
              flush=True)


if __name__ == "__main__":
    main()
