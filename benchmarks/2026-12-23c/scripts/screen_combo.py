"""Issue 13 screen: refinement by a globally normalised gradient step (a Gaussian moves in
proportion to its net push, not ~lr per step as with Adam), and set combinations of the
online, L_SSF-refined and least-squares-consensus masks (GT poses, `cpu` preset)."""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # common.py
from common import scene_setup, l2_step, run
import json, sys, time
from pathlib import Path
import torch
from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.change.fusion import fusion_step, loss_and_grad_sparse
from oscd_core.change.representation import value_floor, value_ceiling
from oscd_core.eval.detect import scores
torch.set_num_threads(1)

out_path = Path(sys.argv[1])
scenes = sys.argv[2:]
rows = json.loads(out_path.read_text())["scenes"] if out_path.exists() else {}

def norm_step(s, i, lr_scale=1.0):
    cfg = s.config
    _, g = loss_and_grad_sparse(s.views[i], s.d, cfg, s.split_matrices(i))
    nz = g[g != 0]
    if nz.numel() == 0:
        return
    s.d.add_(g, alpha=-cfg.lr * lr_scale / float(nz.abs().max()))
    if cfg.project_values:
        s.d.clamp_(min=value_floor(cfg))
    if cfg.max_value is not None:
        s.d.clamp_(max=value_ceiling(cfg))

for scene in scenes:
    scene = Path(scene)
    if scene.name in rows:
        continue
    t0 = time.time()
    su = scene_setup(scene)
    cfg, ref, index, gt, poses, frames = (su[k] for k in ("cfg", "ref", "index", "gt", "poses", "frames"))
    det = OnlineDetector(ref, index, cfg)
    A = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses,
                                               progress=False, sequential=True)}
    S = run(det.state.fork(), 25, fusion_step).masks()
    L = run(det.state.fork(), 25, l2_step).masks()
    res = {"online": A, "ssf25": S, "l2_25": L}
    for k in (25, 100):
        for sc in (1.0, 4.0):
            res[f"norm{k}_x{sc:g}"] = run(det.state.fork(), k, lambda s, i: norm_step(s, i, sc)).masks()
    res["S&(L|A)"] = {n: S[n] & (L[n] | A[n]) for n in A}
    res["A|(S&L)"] = {n: A[n] | (S[n] & L[n]) for n in A}
    res["S|A"] = {n: S[n] | A[n] for n in A}
    f1 = {k: scores(v, gt)["f1"] for k, v in res.items()}
    rows[scene.name] = f1
    print(scene.name, {k: round(v, 4) for k, v in f1.items()}, f"{time.time() - t0:.0f} s", flush=True)
    out_path.write_text(json.dumps({"scenes": rows}, indent=1))
