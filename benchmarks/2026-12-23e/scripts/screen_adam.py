"""Screen: Adam's bias correction per Gaussian (each Gaussian's optimiser starts at its first
nonzero gradient) vs the global one. GT poses, cpu preset, sequential loop. Variants by env VARIANTS."""
import os, sys, json, time, math
sys.path.insert(0, "/work/main/benchmarks/2026-12-23c/scripts")
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from oscd_core.change import fusion as F
from oscd_core.change.representation import value_floor, value_ceiling
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder
from oscd_core.change.config import ChangeConfig
from oscd_core.change.scene import SceneLayout
from oscd_core.recon.reference import build_reference
from oscd_core.eval.detect import scores, train_config
from oscd_core.io import load_gt_masks, read_colmap_model

orig = F.adam_update

def adam_local(state, grad):
    """Per-element bias correction from each element's first nonzero gradient (moments as torch's)."""
    cfg = state.config
    state.step += 1
    t0 = getattr(state, "_t0", None)
    if t0 is None or t0.numel() != grad.numel():
        t0 = torch.full((grad.numel(),), -1, dtype=torch.int64)
        state._t0 = t0
    new = (t0 < 0) & (grad != 0)
    t0[new] = state.step
    n = (state.step - t0 + 1).clamp_min(1).double()
    b1, b2 = cfg.beta1, cfg.beta2
    state.exp_avg.mul_(b1).add_(grad, alpha=1 - b1)
    state.exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1 - b2)
    bc1 = (1 - b1 ** n).float()
    bc2 = (1 - b2 ** n).float()
    denom = (state.exp_avg_sq.sqrt() / bc2.sqrt()).add_(cfg.adam_eps)
    state.d.addcdiv_(state.exp_avg / bc1, denom, value=-cfg.lr)
    if cfg.project_values:
        state.d.clamp_(min=value_floor(cfg))
    if cfg.max_value is not None:
        state.d.clamp_(max=value_ceiling(cfg))

def adam_lazy(state, grad):
    """Lazy Adam: moments and step only where the gradient is nonzero, per-element counts."""
    cfg = state.config
    state.step += 1
    cnt = getattr(state, "_cnt", None)
    if cnt is None or cnt.numel() != grad.numel():
        cnt = torch.zeros(grad.numel(), dtype=torch.int64); state._cnt = cnt
    nz = grad != 0
    cnt += nz
    b1, b2 = cfg.beta1, cfg.beta2
    g = grad[nz]
    m = state.exp_avg[nz] * b1 + (1 - b1) * g
    v = state.exp_avg_sq[nz] * b2 + (1 - b2) * g * g
    state.exp_avg[nz] = m; state.exp_avg_sq[nz] = v
    n = cnt[nz].double()
    bc1 = (1 - b1 ** n).float(); bc2 = (1 - b2 ** n).float()
    state.d[nz] -= cfg.lr * (m / bc1) / ((v / bc2).sqrt() + cfg.adam_eps)
    if cfg.project_values:
        state.d.clamp_(min=value_floor(cfg))
    if cfg.max_value is not None:
        state.d.clamp_(max=value_ceiling(cfg))

VARIANTS = {"global": orig, "local": adam_local, "lazy": adam_lazy}
out_path = Path(sys.argv[1]); scenes = sys.argv[2:]
variants = os.environ.get("VARIANTS", "global,local").split(",")
rows = json.loads(out_path.read_text())["scenes"] if out_path.exists() else {}
for scene in scenes:
    scene = Path(scene)
    real = "lund" in scene.name
    refname = scene.name.split("_n")[0] if "_n1000" in scene.name else scene.name
    cache = Path("/work/cache/real_refs" if real else "/work/cache/bench_update") / refname
    cfg = ChangeConfig.preset("cpu")
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    ref, index = build_reference(layout.reference_images, cache, layout.reference_model,
                                 train=train_config("cpu", 700) if real else "cpu", pose=cfg.pose, progress=False)
    gt = load_gt_masks(layout.gt_masks) if layout.gt_masks is not None else None
    model = read_colmap_model(scene / "inference_scene" / "sparse_gt")
    poses = {Path(n).stem: c for n, c in model.cameras.items()}
    for v in variants:
        key = f"{scene.name}/{v}"
        if key in rows:
            continue
        F.adam_update = VARIANTS[v]
        t0 = time.time()
        frames = frames_from_folder(layout.inference_images, next(iter(poses.values())))
        det = OnlineDetector(ref, index, cfg)
        online = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses,
                                                        progress=False, sequential=True)}
        res = {"online": scores(online, gt) if gt else None}
        del online
        refined = det.refine()
        res["refined"] = scores(refined, gt) if gt else None
        if gt is None:
            res["flagged_refined"] = float(np.mean([m.mean() for m in refined.values()]))
        res["seconds"] = time.time() - t0
        rows[key] = res
        F.adam_update = orig
        print(key, {k: round(x["f1"], 4) if isinstance(x, dict) else x for k, x in res.items()}, flush=True)
        out_path.write_text(json.dumps({"scenes": rows}, indent=1))
        del det, refined
