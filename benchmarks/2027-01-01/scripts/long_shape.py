"""The long round's online loop alone (the `cpu` preset, GT poses): FPS (1 / median seconds per frame)
and median module times per 100-frame block, so the round's course shows, not only its two ends.
usage: long_shape.py SCENE LONG_SITE CACHE N OUT.json [section.key=value ...]"""
import json, sys, time, resource
from pathlib import Path
import numpy as np
from oscd_core.eval.detect import train_config, build_reference, SceneLayout, inference_camera, _run_round
from oscd_core.change.online import OnlineDetector, frames_from_folder
from flows.commands.detect import change_config
scene, long_path, cache = map(Path, sys.argv[1:4])
n, out = int(sys.argv[4]), Path(sys.argv[5])
sets = sys.argv[6:]
cfg = change_config("cpu", sets)
train = train_config("cpu")
layout = SceneLayout.from_dir(scene, use_gt_poses=True)
ref, index = build_reference(layout.reference_images, cache / scene.name, layout.reference_model,
                             train=train, pose=cfg.pose)
lay = SceneLayout.from_dir(long_path, use_gt_poses=True)
intr = inference_camera(lay, ref.cameras)
names = sorted(p.stem for p in Path(lay.inference_images).iterdir())[:n]
det = OnlineDetector(ref, index, cfg)
cam0 = next(iter(ref.cameras.values()))
det.warm_up(cam0.resized(intr.width, intr.height) if not isinstance(intr, dict) else cam0)
t0 = time.process_time()
res, secs, rss = _run_round(det, frames_from_folder(lay.inference_images, intr, only=set(names)))
blocks = []
for b in range(0, len(res), 100):
    rr = res[b:b+100]
    row = {"block": b, "fps": 1 / float(np.median(secs[b:b+100]))}
    for m in ("descriptors", "retrieval", "render", "cues", "fusion", "mask"):
        row[m] = round(float(np.median([r.timings_ms.get(m, np.nan) for r in rr if r.ok])), 1)
    blocks.append(row)
    print(row, flush=True)
print("cpu s", time.process_time() - t0, "ru_maxrss GB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6)
out.write_text(json.dumps(blocks, indent=1))
