"""Issue 13 screen: cue-combination variants on the dev suite (GT poses, cpu preset):
online / refined / pairwise F1 per scene, one process per variant."""
import json, sys, time
from pathlib import Path
import numpy as np, torch, cv2
import oscd_core.change.online as online_mod
from oscd_core.change import cues as cues_mod
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder
from oscd_core.eval.detect import scores
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.recon.reference import build_reference
from oscd_core.change.scene import SceneLayout
from oscd_core.synthetic import dev_suite
torch.set_num_threads(1)
variant = sys.argv[1]
par = json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}
orig = cues_mod.compute_cues

def patched(inference, rendered, config=None, features=None, keep_ssim=False, inference_features=None):
    cc = orig(inference, rendered, config, features, keep_ssim, inference_features)
    P, F = cc.pixel, cc.feature
    if variant == "gate":
        F = F * (P / par["tau"]).clamp(max=1.0)
    elif variant == "gate_sq":
        F = F * ((P / par["tau"]).clamp(max=1.0)) ** 2
    elif variant == "gainfeat":   # features of the frame relit to the render's local luminance
        import math
        a = cues_mod._to_chw(inference); b = cues_mod._to_chw(rendered)
        sig = par["sigma"]; k = 2 * math.ceil(3 * sig) + 1
        la = cues_mod._blur(a.mean(1, keepdim=True), k, sig); lb = cues_mod._blur(b.mean(1, keepdim=True), k, sig)
        g = ((lb + 0.02) / (la + 0.02)).clamp(1 / par.get("gmax", 3.0), par.get("gmax", 3.0))
        a2 = (a * g).clamp(0, 1)
        ext = features if features is not None else cues_mod.get_dense_features(config)
        H, W = a.shape[2:]
        fa = ext(a2[0].permute(1, 2, 0).numpy()); fb = ext(b[0].permute(1, 2, 0).numpy())
        F = cues_mod.feature_cue(fa, fb, H, W, ext.valid_fraction(W, H), config.eps, floor=config.feature_range_floor())
    elif variant == "guided":   # relight gain fine (sf px) where C_pix is low, 8 px elsewhere
        import math
        a = cues_mod._to_chw(inference); b = cues_mod._to_chw(rendered)
        def loggain(s_, eps=0.02):
            k = 2 * math.ceil(3 * s_) + 1
            lum = cues_mod._blur(torch.cat([a.mean(1, keepdim=True), b.mean(1, keepdim=True)], 1), k, s_)
            return (torch.log(lum[:, 1:] + eps) - torch.log(lum[:, :1] + eps)).clamp(-math.log(3), math.log(3))
        w = (1 - P / par["tau"]).clamp(0, 1)[None, None]
        lg = w * loggain(par["sf"]) + (1 - w) * loggain(8.0)
        a2 = (a * torch.exp(lg)).clamp(0, 1)
        ext = features if features is not None else cues_mod.get_dense_features(config)
        H, W = a.shape[2:]
        fa = ext(a2[0].permute(1, 2, 0).numpy()); fb = ext(b[0].permute(1, 2, 0).numpy())
        F = cues_mod.feature_cue(fa, fb, H, W, ext.valid_fraction(W, H), config.eps, floor=config.feature_range_floor())
    elif variant == "fw":
        F = F * par["w"]
    elif variant == "gate_blur":   # gate by the pixel cue's local max (dilated), so edges of objects keep F
        k = par.get("k", 9)
        Pm = torch.from_numpy(cv2.dilate(P.numpy(), np.ones((k, k), np.uint8)))
        F = F * (Pm / par["tau"]).clamp(max=1.0)
    cc.feature = F
    cc.combined = P + F
    return cc
online_mod.compute_cues = patched
rows = {}
REAL = par.pop("real", False)
SET = par.pop("set", {})
CF = par.pop("changefree", False)
def changefree_sites():
    from oscd_core.synthetic import cached_site, get_preset
    out = []
    for preset, seed in (("bench", 11), ("bench_outdoor_360", 15)):
        base = get_preset(preset)
        dcfg = base.model_copy(update={"name": base.name + "_nochange", "changes": base.changes.model_copy(update={"n_changes": (0, 0)})})
        out.append((cached_site(dcfg, seed), f"{base.name}_s{seed}"))
    return out
CFMAP = {}
if CF:
    for p, refname in changefree_sites():
        CFMAP[p.name] = refname
scenes = [p for p, _ in changefree_sites()] if CF else ([Path(f"/work/cache/real/lund_{x}") for x in ("s0", "s1", "s2", "nochange")] if REAL else dev_suite())
if "scenes" in par:
    scenes = [s for s in scenes if any(s.name.endswith(x) for x in par["scenes"])]
for scene in scenes:
    t0 = time.time()
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    cfg = ChangeConfig.preset("cpu", SET)
    from oscd_core.eval.detect import train_config
    ref, index = build_reference(layout.reference_images, Path("/work/cache/bench_update" if not REAL else "/work/cache/real_refs") / CFMAP.get(scene.name, scene.name),
                                 layout.reference_model, pose=cfg.pose, progress=False,
                                 train=train_config("cpu", 700) if REAL else "cpu")
    gt = load_gt_masks(layout.gt_masks)
    model = read_colmap_model(Path(scene) / "inference_scene" / "sparse_gt")
    poses = {Path(n).stem: c for n, c in model.cameras.items()}
    cam0 = next(iter(poses.values()))
    frames = list(frames_from_folder(layout.inference_images, cam0))
    det = OnlineDetector(ref, index, cfg, keep_views=True)
    online = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses, progress=False)}
    pair = {n: (c.combined > 1.0).numpy() for n, c in det.cues.items()}
    from oscd_core.change.snap import edge_guide, snap_mask
    def _snap(m, n):
        r = max(1, round(0.02 * max(m.shape)))
        return snap_mask(m, edge_guide(det.images[n], det.renders[n]), r, 1e-4, max(1, r // 3))
    pair_snap = {n: _snap(m, n) for n, m in pair.items()}
    refined = det.refine()
    if "nochange" in scene.name:
        npx = sum(m.size for m in online.values())
        res = {"flag_online": sum(m.sum() for m in online.values()) / npx * 100, "flag_refined": sum(m.sum() for m in refined.values()) / npx * 100,
               "flag_pairwise": sum(m.sum() for m in pair.values()) / npx * 100}
        res = {k: float(v) for k, v in res.items()}
    else:
        res = {"online": scores(online, gt)["f1"], "refined": scores(refined, gt)["f1"], "pairwise": scores(pair, gt)["f1"],
               "pairwise_snap": scores(pair_snap, gt)["f1"]}
    rows[scene.name] = res
    print(variant, par, scene.name, {k: round(v, 4) for k, v in res.items()}, f"{time.time() - t0:.0f} s", flush=True)
ks = next(iter(rows.values()))
mean = {k: float(np.mean([r[k] for r in rows.values() if k in r])) for k in ks}
print(variant, par, "MEAN", {k: round(v, 4) for k, v in mean.items()}, flush=True)
tag = ("real_" if REAL else "cf_" if CF else "") + variant + "_" + "_".join(f"{k}{v}" for k, v in {**par, **SET}.items() if k != "scenes")
Path(f"/work/exp/s18/screen_{tag}.json").write_text(json.dumps({"variant": variant, "par": par, "scenes": rows, "mean": mean}, indent=1))
