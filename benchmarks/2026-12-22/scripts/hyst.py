import pickle, sys, numpy as np, torch, cv2
from oscd_core.change.config import ChangeConfig
from oscd_core.change import cues as C
from oscd_core.eval.detect import scores
cfg = ChangeConfig.preset("cpu").cues
def hyst(x, hi, lo):
    low = (x > lo).astype(np.uint8)
    n, lab = cv2.connectedComponents(low, connectivity=8)
    keep = np.zeros(n, bool); keep[np.unique(lab[x > hi])] = True; keep[0] = False
    return keep[lab]
for name in sys.argv[1:]:
    d = pickle.load(open(f"/work/exp/s17/dump_{name}.pkl", "rb")); raw = pickle.load(open(f"/work/exp/s18/raw_{name}.pkl", "rb"))
    cm = {n: (C._normalise_pixel(p, cfg) + C.robust_minmax(f, 1.0, cfg.eps, cfg.feature_floor)).numpy() for n, (p, f) in raw.items()}
    out = []
    for hi in (1.0, 1.1, 1.2):
        for lo in (0.7, 0.8, 0.9):
            out.append((hi, lo, round(scores({n: hyst(cm[n], hi, lo) for n in cm}, d["gt"])["f1"], 3)))
    print(name, out)
