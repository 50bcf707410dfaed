"""Old (OLD=1: the base worktree at $BASE, default session 19's) or new code: both online loops on
every dev scene (or the names in $SCENES, comma-separated; cached references), FPS, breakdown,
online (and with REFINE=1 refined) F1. One JSON per run."""
import os, sys, json, time
if os.environ.get("OLD"):
    sys.path.insert(0, os.environ.get("BASE", "/work/exp/s19/base"))
from pathlib import Path
import numpy as np, torch
import oscd_core
assert oscd_core.__file__.startswith(os.environ.get("BASE", "/work/exp/s19/base") if os.environ.get("OLD") else "/work/main"), oscd_core.__file__
from oscd_core.change.config import ChangeConfig
from oscd_core.change.scene import SceneLayout
from oscd_core.change.online import frames_from_folder
from oscd_core.recon.reference import build_reference
from oscd_core.io import load_gt_masks
from oscd_core.eval.detect import compare_loops, inference_camera, scores
from oscd_core.synthetic import dev_suite
out_path = sys.argv[1]
cfg = ChangeConfig.preset("cpu")
rows = {}
names = os.environ.get("SCENES")
for scene in [s for s in dev_suite() if not names or s.name in names.split(",")]:
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    ref, index = build_reference(layout.reference_images, Path("/work/cache/bench_update") / scene.name, layout.reference_model,
                                 train="cpu", pose=cfg.pose, progress=False)
    gt = load_gt_masks(layout.gt_masks)
    intr = inference_camera(layout, ref.cameras)
    frames = list(frames_from_folder(layout.inference_images, intr))
    cam0 = next(iter(ref.cameras.values())).resized(frames[0].camera.width, frames[0].camera.height)
    det, results, loops = compare_loops(ref, index, cfg, frames, gt, cam0, 1)
    row = {"fps_pipelined": loops["pipelined"]["fps"], "fps_sequential": loops["sequential"]["fps"],
           "breakdown_sequential": loops["sequential"]["breakdown_ms"], "breakdown_pipelined": loops["pipelined"]["breakdown_ms"],
           "cpu_ms_per_frame_sequential": loops["sequential"]["cpu_ms_per_frame"], "online_f1": loops["pipelined"]["online"]["f1"],
           "load": loops["pipelined"]["load_avg_1min"], "cores": loops["pipelined"]["available_cores"]}
    if os.environ.get("REFINE"):
        row["refined_f1"] = scores(det.refine(), gt)["f1"]
    rows[scene.name] = row
    print(scene.name, {k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items() if not k.startswith("breakdown")}, flush=True)
    del det, results
mean = {k: float(np.median([r[k] for r in rows.values()])) for k in ("fps_pipelined", "fps_sequential")}
mean.update({k: float(np.mean([r[k] for r in rows.values() if k in r])) for k in ("online_f1", "refined_f1") if any(k in r for r in rows.values())})
mods = rows[next(iter(rows))]["breakdown_sequential"].keys()
mean["breakdown_sequential_median"] = {m: float(np.median([r["breakdown_sequential"][m]["median"] if isinstance(r["breakdown_sequential"][m], dict) else r["breakdown_sequential"][m] for r in rows.values()])) for m in mods}
print("MEAN", json.dumps(mean), flush=True)
Path(out_path).write_text(json.dumps({"code": "old" if os.environ.get("OLD") else "new", "scenes": rows, "summary": mean}, indent=1))
