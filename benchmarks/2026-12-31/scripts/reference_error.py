"""Session 31's prototype (dropped): a reference error e_g per Gaussian from the survey itself (the
combined cue of every reference image against its own render, spread over the Gaussians by the blending
weights: e_g = Σ w·C_ref / Σ w), subtracted from each frame's cue before the fusion as alpha·W_view·e.
usage: reference_error.py tiny           (the tests' tiny site: distractor round flagged, change round F1)
       reference_error.py OUT.json SCENE…  (GT poses, the `cpu` preset; online / refined F1, flagged)
ALPHA: the alphas, comma-separated (default 0,1)."""
import os, sys, json, time, numpy as np, torch
torch.set_num_threads(1)
from pathlib import Path
from oscd_core.io import read_image
from oscd_core.change import online as ON
from oscd_core.change.cues import compute_cues
from oscd_core.eval.detect import scores

def ref_error(det, ref):
    cfg = det.config
    N = len(det.gaussians.means)
    num = torch.zeros(N, dtype=torch.float64); den = torch.zeros(N, dtype=torch.float64)
    for name, cam in ref.cameras.items():
        img = read_image(ref.images[name]).astype(np.float32)
        img, c = ON._fit_size(img[..., :3], cam, cfg.max_side)
        rendered, view = det.render_reference(c, cfg.fusion.min_weight)
        cues = compute_cues(img, rendered, cfg.cues, det.features)
        W, WT = view.matrices()
        num += torch.mv(WT, cues.combined.reshape(-1).float()).double()
        den += torch.mv(WT, torch.ones(W.shape[0])).double()
    return (num / den.clamp_min(1e-3)).float(), den.float()

ALPHAS = [float(a) for a in os.environ.get("ALPHA", "0,1").split(",")]

def patch(det, e, alpha):
    def cue_frame(p, _det=det):
        p = ON.OnlineDetector.cue_frame(_det, p)
        if p.result is None and alpha > 0:
            E = p.view.render(e)
            p.view.cue = (p.view.cue - alpha * E).clamp_min(0.0).contiguous()
        return p
    det.cue_frame = cue_frame

def run_tiny():
    sys.argv = [sys.argv[0], "/tmp/reference_error_tiny.json"]
    sys.path.insert(0, "/work/main/benchmarks/2026-12-26/scripts")
    src = open("/work/main/benchmarks/2026-12-26/scripts/tiny_distractors.py").read().split("def run(s, cfg):")[0]
    g = {"__file__": "/work/main/benchmarks/2026-12-26/scripts/tiny_distractors.py"}
    exec(src, g)
    from oscd_core.change import SceneLayout, inference_camera
    from oscd_core.change.config import ChangeConfig
    from oscd_core.change.baselines import pairwise_masks
    from oscd_core.io import load_gt_masks
    ref, index = g["ref"], g["index"]
    cfg = ChangeConfig.preset("cpu")
    det0 = ON.OnlineDetector(ref, index, cfg)
    e, den = ref_error(det0, ref)
    print("e_g quantiles", np.quantile(e[den > 0.1].numpy(), [0.1, 0.5, 0.9, 0.99]).round(3))
    for alpha in ALPHAS:
        out = []
        for s in (g["dis"], g["site"]):
            l = SceneLayout.from_dir(s)
            det = ON.OnlineDetector(ref, index, cfg, keep_views=True)
            patch(det, e, alpha)
            res = [r for r in ON.detect_online(ref, index, ON.frames_from_folder(l.inference_images, inference_camera(l, ref.cameras)), cfg, detector=det, progress=False) if r.ok]
            on = {r.name: r.mask for r in res}
            rf = det.refine()
            gt = load_gt_masks(l.gt_masks)
            if s == g["dis"]:
                out += [np.mean([m.mean() for m in on.values()]), np.mean([m.mean() for m in rf.values()])]
            else:
                out += [scores(on, gt)["f1"], scores(rf, gt)["f1"]]
        print(f"alpha {alpha}: distractors flagged online {out[0]:.4f} refined {out[1]:.4f}; change round F1 {out[2]:.3f} / {out[3]:.3f}", flush=True)

def run_scenes(scenes, out_path):
    sys.path.insert(0, "/work/main/benchmarks/2026-12-23c/scripts")
    from common import scene_setup
    rows = json.loads(Path(out_path).read_text()) if Path(out_path).exists() else {}
    for scene in map(Path, scenes):
        su = scene_setup(scene)
        det0 = ON.OnlineDetector(su["ref"], su["index"], su["cfg"])
        t0 = time.perf_counter()
        e, den = ref_error(det0, su["ref"])
        te = time.perf_counter() - t0
        for alpha in ALPHAS:
            key = f"{alpha}|{scene.name}"
            if key in rows:
                continue
            det = ON.OnlineDetector(su["ref"], su["index"], su["cfg"])
            patch(det, e, alpha)
            on = {r.name: r.mask for r in ON.detect_online(su["ref"], su["index"], su["frames"], su["cfg"], detector=det,
                                                          poses=su["poses"], progress=False, sequential=True)}
            rf = ON.refine(det.state, progress=None)
            gt = su["gt"]
            r = {"online": scores(on, gt)["f1"] if gt else None, "refined": scores(rf, gt)["f1"] if gt else None,
                 "flagged_online": float(np.mean([m.mean() for m in on.values()])),
                 "flagged_refined": float(np.mean([m.mean() for m in rf.values()])), "ref_error_s": te}
            rows[key] = r
            print(key, " ".join(f"{k} {v:.4f}" for k, v in r.items() if v is not None), flush=True)
            Path(out_path).write_text(json.dumps(rows, indent=1))

if __name__ == "__main__":
    if sys.argv[1] == "tiny":
        run_tiny()
    else:
        run_scenes(sys.argv[2:], sys.argv[1])
