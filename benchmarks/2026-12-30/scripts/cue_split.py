"""What each part of the cpu preset's cues costs in `compute_cues`: one dev frame against its render (GT
pose), the default and the default without the colour cue (`colour_floor` 0), without C_feat's refit
(`feature_guide_radius` 0) and without both, interleaved, one thread; medians over REPEATS.
usage: cue_split.py SCENE OUT.json [REPEATS]"""
import json, statistics, sys, time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "2026-12-23c" / "scripts"))
from common import frame_and_render, scene_setup
from oscd_core.change.cues import compute_cues, get_dense_features

scene, out, repeats = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 30
su = scene_setup(scene)
f, ren = frame_and_render(su)
base = su["cfg"].cues
variants = {"default": base, "no colour cue": base.model_copy(update={"colour_floor": 0.0}),
            "no refit": base.model_copy(update={"feature_guide_radius": 0}),
            "neither": base.model_copy(update={"colour_floor": 0.0, "feature_guide_radius": 0})}
ext = get_dense_features(base)
times = {k: [] for k in variants}
for _ in range(repeats):
    for k, cfg in variants.items():
        t0 = time.perf_counter()
        compute_cues(f.image, ren, cfg, ext)
        times[k].append((time.perf_counter() - t0) * 1e3)
med = {k: statistics.median(v) for k, v in times.items()}
print(f"| compute_cues, {scene.name}, {f.image.shape[1]}x{f.image.shape[0]} | ms (median of {repeats}) | / default |")
print("|---|---|---|")
for k, v in med.items():
    print(f"| {k} | {v:.1f} | {v / med['default']:.3f} |")
out.write_text(json.dumps({"scene": scene.name, "repeats": repeats, "median_ms": med}, indent=1))
