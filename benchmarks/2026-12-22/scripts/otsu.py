import pickle, sys, numpy as np, torch, cv2
from oscd_core.change.config import ChangeConfig
from oscd_core.change import cues as C
from oscd_core.eval.detect import scores
cfg = ChangeConfig.preset("cpu").cues
def otsu(x, lo, hi):
    h, e = np.histogram(np.clip(x, 0, 2), bins=200, range=(0, 2))
    c = (e[:-1] + e[1:]) / 2; w = h.cumsum(); w2 = w[-1] - w; m = (h * c).cumsum(); mt = m[-1]
    with np.errstate(all="ignore"):
        var = (mt * w / w[-1] - m) ** 2 / (w * w2)
    return float(np.clip(c[np.nanargmax(var[:-1])], lo, hi))
for name in sys.argv[1:]:
    d = pickle.load(open(f"/work/exp/s17/dump_{name}.pkl", "rb")); raw = pickle.load(open(f"/work/exp/s18/raw_{name}.pkl", "rb"))
    cm = {n: (C._normalise_pixel(p, cfg) + C.robust_minmax(f, 1.0, cfg.eps, cfg.feature_floor)).numpy() for n, (p, f) in raw.items()}
    ts = {n: otsu(cm[n], 0, 2) for n in cm}
    print(name, "otsu thr p10/50/90", np.percentile(list(ts.values()), [10, 50, 90]).round(3))
    for lo, hi in ((0, 2), (0.7, 1.2), (0.8, 1.2)):
        print("   clip", lo, hi, round(scores({n: cm[n] > np.clip(ts[n], lo, hi) for n in cm}, d["gt"])["f1"], 3))
