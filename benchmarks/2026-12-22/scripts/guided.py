"""Feature cue with a relight gain that is fine (sigma_f) where C_pix says 'same texture' and coarse (8 px) elsewhere."""
import pickle, sys, math, json, numpy as np, torch
from oscd_core.change.config import ChangeConfig
from oscd_core.change import cues as C
from oscd_core.eval.detect import scores
torch.set_num_threads(1)
name, sf, tau = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
d = pickle.load(open(f"/work/exp/s17/dump_{name}.pkl", "rb")); raw = pickle.load(open(f"/work/exp/s18/raw_{name}.pkl", "rb"))
cfg = ChangeConfig.preset("cpu").cues
ext = C.get_dense_features(cfg)
def loggain(a, b, s, eps=0.02):
    k = 2 * math.ceil(3 * s) + 1
    lum = C._blur(torch.cat([a.mean(1, keepdim=True), b.mean(1, keepdim=True)], 1), k, s)
    return (torch.log(lum[:, 1:] + eps) - torch.log(lum[:, :1] + eps)).clamp(-math.log(3), math.log(3))
cm = {}
for n in sorted(d["refined"]):
    img = np.asarray(d["image"][n], np.float32); ren = np.asarray(d["render"][n], np.float32)
    a, b = C._to_chw(img), C._to_chw(ren)
    cpix = C._normalise_pixel(raw[n][0], cfg)
    w = (1 - cpix / tau).clamp(0, 1)[None, None]
    lg = w * loggain(a, b, sf) + (1 - w) * loggain(a, b, 8.0)
    ia = (a * torch.exp(lg)).clamp(0, 1)
    H, W = a.shape[2:]
    fa = ext(ia[0].permute(1, 2, 0).numpy()); fb = ext(b[0].permute(1, 2, 0).numpy())
    cf = C.feature_cue(fa, fb, H, W, ext.valid_fraction(W, H), cfg.eps, floor=cfg.feature_range_floor())
    cm[n] = (cpix + cf).numpy()
pickle.dump(cm, open(f"/work/exp/s18/cm_{name}_{sf}_{tau}.pkl", "wb"))
print(name, sf, tau, "F1 by thr", [(t, round(scores({n: cm[n] > t for n in cm}, d["gt"])["f1"], 3)) for t in (0.7, 0.8, 0.9, 1.0, 1.1)], flush=True)
