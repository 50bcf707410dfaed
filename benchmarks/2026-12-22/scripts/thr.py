import pickle, sys, numpy as np, torch
from oscd_core.change.config import ChangeConfig
from oscd_core.change import cues as C
from oscd_core.eval.detect import scores
cfg = ChangeConfig.preset("cpu").cues
for name in sys.argv[1:]:
    d = pickle.load(open(f"/work/exp/s17/dump_{name}.pkl", "rb")); raw = pickle.load(open(f"/work/exp/s18/raw_{name}.pkl", "rb"))
    cm = {n: (C._normalise_pixel(p, cfg) + C.robust_minmax(f, 1.0, cfg.eps, cfg.feature_floor)).numpy() for n, (p, f) in raw.items()}
    bg = np.concatenate([cm[n][~d["gt"][n]] for n in cm]); fg = np.concatenate([cm[n][d["gt"][n]] for n in cm])
    print(name, "bg p50/90/95/99", np.percentile(bg, [50, 90, 95, 99]).round(3), "fg p10/50", np.percentile(fg, [10, 50]).round(3))
    print("  F1 by thr", [(t, round(scores({n: cm[n] > t for n in cm}, d["gt"])["f1"], 3)) for t in (0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2)])
    per = [(np.median(cm[n]), np.percentile(cm[n], 90)) for n in cm]
    print("  per-frame median C: %.3f-%.3f ; p90 %.3f-%.3f" % (min(p[0] for p in per), max(p[0] for p in per), min(p[1] for p in per), max(p[1] for p in per)))
