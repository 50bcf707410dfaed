"""Issue 13 screen: refined masks from states local in time (GT poses, the `cpu` preset).

For every frame the online state after its commit is kept (d, Adam moments, step). Variants:
- lagW: frame i's mask from the online state after frame min(i+W, n-1), no extra steps;
- blockB_end / blockB_final: consecutive blocks of B frames, each refined with 25 steps per
  member view drawn only from the block, starting from the online state after the block's
  last frame (_end) or from the final online state (_final); masks of the members;
- final0: every mask from the final online state, no extra steps;
- refined: the default (25 steps per view over all views from the final state)."""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # common.py
from common import scene_setup
import json, sys, time
from pathlib import Path
import numpy as np, torch
from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.change.fusion import fusion_step
from oscd_core.eval.detect import scores
torch.set_num_threads(1)

out_path = Path(sys.argv[1])
scenes = sys.argv[2:]
rows = json.loads(out_path.read_text())["scenes"] if out_path.exists() else {}

def restore(det, snap):
    s = det.state.fork()
    s.d, s.exp_avg, s.exp_avg_sq, s.step = (snap[0].clone(), snap[1].clone(), snap[2].clone(), snap[3])
    return s

def local_refine(s, members, steps_per_view, seed):
    rng = np.random.default_rng(seed)
    for i in rng.choice(members, size=steps_per_view * len(members)):
        fusion_step(s, int(i))
    return s

for scene in scenes:
    scene = Path(scene)
    if scene.name in rows:
        continue
    t0 = time.time()
    su = scene_setup(scene)
    cfg, ref, index, gt, poses, frames = (su[k] for k in ("cfg", "ref", "index", "gt", "poses", "frames"))
    t_ref = time.time() - t0
    det = OnlineDetector(ref, index, cfg)
    online, snaps = {}, []
    for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses, progress=False, sequential=True):
        online[r.name] = r.mask
        st = det.state
        snaps.append((st.d.clone(), st.exp_avg.clone(), st.exp_avg_sq.clone(), st.step))
    names = det.state.names
    n = len(names)
    res = {"frames": n, "online": scores(online, gt)["f1"]}
    fin = det.state.fork()
    res["final0"] = scores(fin.masks(), gt)["f1"]
    for W in (1, 3, 6):
        m = {}
        for i in range(n):
            m[names[i]] = restore(det, snaps[min(i + W, n - 1)]).mask(i)
        res[f"lag{W}"] = scores(m, gt)["f1"]
    for B in (5, 10):
        for start in ("end", "final"):
            m = {}
            for b0 in range(0, n, B):
                members = list(range(b0, min(n, b0 + B)))
                s = restore(det, snaps[members[-1]] if start == "end" else snaps[-1])
                local_refine(s, members, 25, b0)
                for i in members:
                    m[names[i]] = s.mask(i)
            res[f"block{B}_{start}"] = scores(m, gt)["f1"]
    refined = det.refine()
    res["refined"] = scores(refined, gt)["f1"]
    res["seconds"] = time.time() - t0 - t_ref
    rows[scene.name] = res
    print(scene.name, {k: round(v, 4) for k, v in res.items()}, flush=True)
    out_path.write_text(json.dumps({"scenes": rows}, indent=1))
