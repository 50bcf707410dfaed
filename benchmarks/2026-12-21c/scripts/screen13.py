"""Issue 13 screen on the dev suite with GT poses: online and refined masks of the `cpu` preset,
and refined-mask rules that cannot grow a region the online masks did not have."""
import json, sys, time
from pathlib import Path
import numpy as np, torch, cv2
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder
from oscd_core.eval.detect import scores
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.recon.reference import build_reference
from oscd_core.change.scene import SceneLayout
from oscd_core.synthetic import dev_suite
torch.set_num_threads(1)

def overlap_rule(refined, online, min_px=1):
    out = {}
    for n, r in refined.items():
        o = online.get(n)
        if o is None or not r.any():
            out[n] = r; continue
        k, lab = cv2.connectedComponents(r.astype(np.uint8), connectivity=8)
        cnt = np.bincount(lab[r & o], minlength=k); keep = cnt >= min_px; keep[0] = False
        out[n] = keep[lab]
    return out

rows = {}
for scene in dev_suite():
    t0 = time.time()
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    cfg = ChangeConfig.preset("cpu")
    ref, index = build_reference(layout.reference_images, Path("/work/cache/bench_update") / scene.name,
                                 layout.reference_model, pose=cfg.pose, progress=False)
    gt = load_gt_masks(layout.gt_masks)
    model = read_colmap_model(Path(scene) / "inference_scene" / "sparse_gt")
    poses = {Path(n).stem: c for n, c in model.cameras.items()}
    cam0 = next(iter(poses.values()))
    frames = list(frames_from_folder(layout.inference_images, cam0))
    det = OnlineDetector(ref, index, cfg)
    online = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses, progress=False)}
    refined = det.refine()
    res = {"online": scores(online, gt)["f1"], "refined": scores(refined, gt)["f1"]}
    for px in (1, 20):
        res[f"refined_overlap{px}"] = scores(overlap_rule(refined, online, px), gt)["f1"]
    res["refined_or_online"] = scores({n: refined[n] | online[n] for n in refined}, gt)["f1"]
    res["refined_and_online_dil"] = scores({n: refined[n] & (cv2.dilate(online[n].astype(np.uint8), np.ones((11, 11), np.uint8)) > 0) for n in refined}, gt)["f1"]
    rows[scene.name] = res
    print(scene.name, {k: round(v, 4) for k, v in res.items()}, f"{time.time() - t0:.0f} s", flush=True)
mean = {k: float(np.mean([r[k] for r in rows.values()])) for k in next(iter(rows.values()))}
print("mean", {k: round(v, 4) for k, v in mean.items()})
Path("/work/exp/s15/screen13.json").write_text(json.dumps({"scenes": rows, "mean": mean}, indent=1))
