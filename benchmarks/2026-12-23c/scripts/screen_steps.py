"""Issue 13 screen: the refinement's budget and objective (GT poses, the `cpu` preset).

From the final online state: k extra L_SSF steps per view (k = 0, 5, 10, 25 = the default);
the least-squares consensus m ≈ C/2 (a refinement with a fixed point: no drift) with k steps
per view; each variant's masks by the preset's own mask rule."""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # common.py
from common import scene_setup, l2_step, run
import json, sys, time
from pathlib import Path
import torch
from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.change.fusion import fusion_step
from oscd_core.eval.detect import scores, flagged_fraction
torch.set_num_threads(1)

out_path = Path(sys.argv[1])
scenes = sys.argv[2:]
rows = json.loads(out_path.read_text())["scenes"] if out_path.exists() else {}

for scene in scenes:
    scene = Path(scene)
    if scene.name in rows:
        continue
    t0 = time.time()
    su = scene_setup(scene)
    cfg, ref, index, gt, poses, frames = (su[k] for k in ("cfg", "ref", "index", "gt", "poses", "frames"))
    t_ref = time.time() - t0
    det = OnlineDetector(ref, index, cfg)
    online = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses,
                                                    progress=False, sequential=True)}
    names = det.state.names
    shape = next(iter(online.values())).shape
    def score(m):
        return {"f1": scores(m, gt)["f1"] if gt else None, "flagged": flagged_fraction(m, names, shape)}
    res = {"frames": len(names), "online": score(online)}
    for k in (0, 5, 10, 25):
        res[f"ssf{k}"] = score(run(det.state.fork(), k, fusion_step).masks())
    for k in (10, 25, 50):
        res[f"l2_{k}"] = score(run(det.state.fork(), k, l2_step).masks())
    res["seconds"] = time.time() - t0 - t_ref
    rows[scene.name] = res
    print(scene.name, {k: (v if not isinstance(v, dict) else (round(v["f1"], 4) if v["f1"] is not None else round(v["flagged"], 5)))
                       for k, v in res.items()}, flush=True)
    out_path.write_text(json.dumps({"scenes": rows}, indent=1))
