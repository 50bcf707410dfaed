"""The screens' shared loop: per scene (`../../2026-12-23c/scripts/common.scene_setup`: cached reference,
GT poses and masks) and per variant, the online round (sequential, the `cpu` preset) and its refinement,
scored, appended to OUT's JSON (scenes already there are kept). A variant is a name and a context manager
that patches the code for its run; `overrides` (`--set`-style) apply to the preset for every variant."""
import json, os, sys, time
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import scene_setup            # noqa: E402
from pathlib import Path

import numpy as np

from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.config import apply_overrides
from oscd_core.eval.detect import scores


def screen(out_path: Path, scenes: list[str], variants: dict, overrides: dict | None = None) -> None:
    rows = json.loads(out_path.read_text())["scenes"] if out_path.exists() else {}
    for scene in map(Path, scenes):
        todo = [k for k in variants if f"{scene.name}/{k}" not in rows]
        if not todo:
            continue
        su = scene_setup(scene)
        cfg, ref, index, gt = apply_overrides(su["cfg"], overrides or {}), su["ref"], su["index"], su["gt"]
        for key in todo:
            t0 = time.time()
            with variants[key]():
                det = OnlineDetector(ref, index, cfg)
                online = {r.name: r.mask for r in detect_online(ref, index, su["frames"], cfg, detector=det,
                                                                poses=su["poses"], progress=False, sequential=True)}
                refined = det.refine()
            res = {"online": scores(online, gt) if gt else None, "refined": scores(refined, gt) if gt else None}
            if gt is None:
                res["flagged"] = [float(np.mean([m.mean() for m in online.values()])),
                                  float(np.mean([m.mean() for m in refined.values()]))]
            res["seconds"] = time.time() - t0
            rows[f"{scene.name}/{key}"] = res
            print(f"{scene.name}/{key}", {k: round(x["f1"], 4) if isinstance(x, dict) else x for k, x in res.items()},
                  flush=True)
            out_path.write_text(json.dumps({"scenes": rows}, indent=1))
            del det, online, refined
