"""Pairwise F1 of cue normalisations on dumped frames: raw cues once, then each variant."""
import pickle, sys, numpy as np, torch
from oscd_core.change.config import ChangeConfig
from oscd_core.change import cues as C
from oscd_core.eval.detect import scores
torch.set_num_threads(1)
name = sys.argv[1]
d = pickle.load(open(f"/work/exp/s17/dump_{name}.pkl", "rb"))
cfg = ChangeConfig.preset("cpu").cues
ext = C.get_dense_features(cfg)
raw = {}
for n in sorted(d["refined"]):
    img = np.asarray(d["image"][n], np.float32); ren = np.asarray(d["render"][n], np.float32)
    a, b = C._to_chw(img), C._to_chw(ren)
    p, _ = C._pixel_cue(a, b, cfg, want_ssim=False)
    ia = C.relit(a, b, cfg.feature_relight_sigma)
    H, W = a.shape[2:]
    fa = ext(ia[0].permute(1, 2, 0).numpy()); fb = ext(b[0].permute(1, 2, 0).numpy())
    f = C.feature_cue(fa, fb, H, W, ext.valid_fraction(W, H), cfg.eps, normalise=False)
    raw[n] = (p, f)
pickle.dump(raw, open(f"/work/exp/s18/raw_{name}.pkl", "wb"))
def norm(x, lo_kind, q, floor):
    flat = x.reshape(-1)
    lo = flat.min() if lo_kind == "min" else flat.median()
    hi = flat.max() if q >= 1 else torch.quantile(flat, q)
    return ((x - lo) / (hi - lo).clamp_min(floor)).clamp(0, 1)
variants = {"base": (("min", .98, .3), ("min", 1, 7.0)),
            "feat_med": (("min", .98, .3), ("med", 1, 7.0)),
            "both_med": (("med", .98, .3), ("med", 1, 7.0)),
            "feat_med_f5": (("min", .98, .3), ("med", 1, 5.0)),
            }
for v, (pp, ff) in variants.items():
    pw = {n: ((norm(p, *pp) + norm(f, *ff)) > 1.0).numpy() for n, (p, f) in raw.items()}
    best = max((scores({n: ((norm(p, *pp) + norm(f, *ff)) > t).numpy() for n, (p, f) in raw.items()}, d["gt"])["f1"], t) for t in (0.8, 0.9, 1.1, 1.2))
    print(name, v, "pairwise F1 %.4f" % scores(pw, d["gt"])["f1"], "other thr", best, flush=True)
