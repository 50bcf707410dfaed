"""Screen: view-dependent change values (a degree-1 SH lobe per Gaussian) against the constant one.
c_v(g) = clamp(0.5 + 0.282·d0 + Y1·(dir_v(g)·d1) [· k], 0, 1), dir_v(g) the unit vector from the Gaussian to
view v's camera centre. GT poses, cpu preset, sequential. Env: VARIANTS (e.g. base,sh1), SHSCALE, SHDECAY."""
import os, sys, json, time, math
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from oscd_core.change import fusion as F
from oscd_core.change import representation as R
from oscd_core.change.representation import value_floor, value_ceiling
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder
from oscd_core.change.config import ChangeConfig
from oscd_core.change.scene import SceneLayout
from oscd_core.recon.reference import build_reference
from oscd_core.eval.detect import scores, train_config
from oscd_core.io import load_gt_masks, read_colmap_model

Y1 = 0.4886025119029199 * float(os.environ.get("SHSCALE", "1"))
DECAY = float(os.environ.get("SHDECAY", "0"))
orig_step, orig_map = F.fusion_step, R.ChangeState.change_map

def dirs_of(state, v):
    key = "_dirs"
    if v.__dict__.get(key) is None:
        c = torch.as_tensor(v.camera.center, dtype=torch.float32)
        d = c[None] - state.geometry.means.float()
        v.__dict__[key] = d / d.norm(dim=1, keepdim=True).clamp_min(1e-9)
    return v.__dict__[key]

def ensure(state):
    if state.d.dim() == 1:
        n = state.d.numel()
        state.d = torch.cat([state.d[:, None], torch.zeros(n, 3)], 1)
        state.exp_avg = torch.cat([state.exp_avg[:, None], torch.zeros(n, 3)], 1)
        state.exp_avg_sq = torch.cat([state.exp_avg_sq[:, None], torch.zeros(n, 3)], 1)

def x_of(state, v):
    cfg = state.config
    return cfg.value_offset + cfg.value_scale * state.d[:, 0] + Y1 * (dirs_of(state, v) * state.d[:, 1:]).sum(1)

def step_sh(state, i, path=None, backend="torch"):
    ensure(state)
    cfg = state.config
    v = state.views[i]
    x = x_of(state, v)
    c = x.clamp(0.0, cfg.max_value or 1e9)
    W, WT = v.matrices()
    m = torch.mv(W, c)
    M = torch.sigmoid(m.clamp(0.0, 1.0))
    C = v.cue; P = m.numel()
    mean_m = M.mean()
    g_M = -C + 2.0 * mean_m / (1.0 + mean_m * mean_m)
    inside = (m >= 0.0) & (m <= 1.0)
    g_m = g_M * (M * (1.0 - M)) * inside / P
    g_c = torch.mv(WT, g_m) * ((x >= 0.0) & (x <= (cfg.max_value or 1e9)))
    g = torch.cat([(g_c * cfg.value_scale)[:, None], (g_c * Y1)[:, None] * dirs_of(state, v)], 1)
    if DECAY > 0:
        g[:, 1:] += DECAY * state.d[:, 1:] * (g_c != 0)[:, None]
    state.step += 1
    b1, b2 = cfg.beta1, cfg.beta2
    state.exp_avg.mul_(b1).add_(g, alpha=1 - b1)
    state.exp_avg_sq.mul_(b2).addcmul_(g, g, value=1 - b2)
    bc1 = 1 - b1 ** state.step; bc2 = 1 - b2 ** state.step
    denom = (state.exp_avg_sq.sqrt() / math.sqrt(bc2)).add_(cfg.adam_eps)
    state.d.addcdiv_(state.exp_avg, denom, value=-cfg.lr / bc1)
    state.d[:, 0].clamp_(min=value_floor(cfg), max=value_ceiling(cfg))
    return 0.0

def map_sh(self, i):
    if self.d.dim() == 1:
        return orig_map(self, i)
    v = self.views[i]
    c = x_of(self, v).clamp(0.0, 1.0)
    return torch.mv(v.matrices()[0], c).clamp(0, 1).reshape(v.height, v.width)

out_path = Path(sys.argv[1]); scenes = sys.argv[2:]
variants = os.environ.get("VARIANTS", "base,sh1").split(",")
tag = os.environ.get("TAG", "")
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
    for var in variants:
        key = f"{scene.name}/{var}{tag if var != 'base' else ''}"
        if key in rows:
            continue
        if var == "sh1":
            F.fusion_step, R.ChangeState.change_map = step_sh, map_sh
        t0 = time.time()
        frames = frames_from_folder(layout.inference_images, next(iter(poses.values())))
        det = OnlineDetector(ref, index, cfg)
        online = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses,
                                                        progress=False, sequential=True)}
        refined = det.refine()
        res = {"online": scores(online, gt) if gt else None, "refined": scores(refined, gt) if gt else None}
        if gt is None:
            res["flagged"] = [float(np.mean([m.mean() for m in online.values()])), float(np.mean([m.mean() for m in refined.values()]))]
        res["seconds"] = time.time() - t0
        F.fusion_step, R.ChangeState.change_map = orig_step, orig_map
        rows[key] = res
        print(key, {k: round(x["f1"], 4) if isinstance(x, dict) else x for k, x in res.items()}, flush=True)
        out_path.write_text(json.dumps({"scenes": rows}, indent=1))
        del det, refined, online
