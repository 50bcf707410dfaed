"""The cost of `cues.feature_guide_radius` in `compute_cues`: one dev frame against its render (GT pose),
the cpu preset's cues with and without the refit, interleaved, one thread; medians over REPEATS.
usage: cue_cost.py SCENE [REPEATS]  (prints a table, writes cue_cost.json beside this script's folder)"""
import json, statistics, sys, time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "2026-12-23c" / "scripts"))
from common import frame_and_render, scene_setup
from oscd_core.change.cues import compute_cues, get_dense_features

scene, repeats = Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 30
su = scene_setup(scene)
f, ren = frame_and_render(su)
on = su["cfg"].cues
off = on.model_copy(update={"feature_guide_radius": 0})
ext = get_dense_features(on)
dense = ext(f.image)
times = {"refit": [], "off": []}
for _ in range(repeats):
    for k, cfg in (("refit", on), ("off", off)):
        t0 = time.perf_counter()
        compute_cues(f.image, ren, cfg, ext, inference_features=dense if cfg.feature_relight_sigma == 0 else None)
        times[k].append((time.perf_counter() - t0) * 1e3)
med = {k: statistics.median(v) for k, v in times.items()}
print(f"| compute_cues, {scene.name}, {f.image.shape[1]}x{f.image.shape[0]} | ms (median of {repeats}) |")
print("|---|---|")
for k, v in med.items():
    print(f"| {k} | {v:.1f} |")
print(f"| refit / off | {med['refit'] / med['off']:.3f} |")
out = Path(__file__).resolve().parents[1] / "cue_cost.json"
out.write_text(json.dumps({"scene": scene.name, "repeats": repeats, "median_ms": med,
                           "ratio": med["refit"] / med["off"]}, indent=1))
