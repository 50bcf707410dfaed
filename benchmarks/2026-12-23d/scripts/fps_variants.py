"""Pipelined online loops with different settings, in one process, alternately REPEATS times, on
the dev scenes in $SCENES (default all; cached references in /work/cache/bench_update, localised
poses): per variant and scene the median FPS, the CPU per frame, the online F1, and whether the
masks are the same as the first variant's. Usage: fps_variants.py OUT.json VARIANT..., a variant
being `--set`-style assignments joined by ';' ("" for the `cpu` preset as it is), e.g.
"loop.workers=localise|render" or "cues.feature_upsample=1.5;pose.shortlist=4"."""
import json, os, sys
from pathlib import Path

import numpy as np
import torch

from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, frames_from_folder
from oscd_core.change.scene import SceneLayout
from oscd_core.config import apply_overrides, parse_assignments
from oscd_core.eval.detect import inference_camera, run_loop, scores
from oscd_core.io import load_gt_masks
from oscd_core.recon.reference import build_reference
from oscd_core.synthetic import dev_suite

out_path, variants = sys.argv[1], sys.argv[2:]
repeats = int(os.environ.get("REPEATS", "3"))
names = os.environ.get("SCENES")
base = ChangeConfig.preset("cpu")
configs = {v: apply_overrides(base, parse_assignments([a for a in v.split(";") if a])) for v in variants}
rows = {}
for scene in [s for s in dev_suite() if not names or s.name in names.split(",")]:
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    ref, index = build_reference(layout.reference_images, Path("/work/cache/bench_update") / scene.name,
                                 layout.reference_model, train="cpu", pose=base.pose, progress=False)
    gt = load_gt_masks(layout.gt_masks)
    frames = list(frames_from_folder(layout.inference_images, inference_camera(layout, ref.cameras)))
    cam0 = next(iter(ref.cameras.values())).resized(frames[0].camera.width, frames[0].camera.height)
    figs = {v: [] for v in variants}
    first = None
    for _ in range(repeats):
        for v, cfg in configs.items():
            det = OnlineDetector(ref, index, cfg)
            det.warm_up(cam0)
            results, fig = run_loop(det, frames, sequential=False)
            masks = {r.name: r.mask for r in results}
            first = masks if first is None else first
            fig["same_masks"] = masks.keys() == first.keys() and all(np.array_equal(first[k], masks[k]) for k in first)
            fig["f1"] = scores(masks, gt)["f1"]
            figs[v].append(fig)
            del det, results
    rows[scene.name] = {v: {"fps": float(np.median([f["fps"] for f in fs])), "fps_runs": [f["fps"] for f in fs],
                            "cpu_ms_per_frame": float(np.median([f["cpu_ms_per_frame"] for f in fs])),
                            "cores": float(np.median([f["available_cores"] for f in fs])),
                            "same_masks": all(f["same_masks"] for f in fs), "f1": fs[0]["f1"]} for v, fs in figs.items()}
    print(scene.name, {v: (round(r["fps"], 2), round(r["f1"], 4)) for v, r in rows[scene.name].items()}, flush=True)
summary = {v: {"fps_median": float(np.median([r[v]["fps"] for r in rows.values()])),
               "cpu_ms_median": float(np.median([r[v]["cpu_ms_per_frame"] for r in rows.values()])),
               "online_f1_mean": float(np.mean([r[v]["f1"] for r in rows.values()])),
               "same_masks": all(r[v]["same_masks"] for r in rows.values())} for v in variants}
print("SUMMARY", json.dumps(summary), flush=True)
Path(out_path).write_text(json.dumps({"repeats": repeats, "torch_threads": torch.get_num_threads(),
                                      "scenes": rows, "summary": summary}, indent=1))
