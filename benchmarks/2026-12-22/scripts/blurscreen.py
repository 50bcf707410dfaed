"""Pairwise F1 (C > 1) of the cues when the frame is blurred by sigma before XFeat (feature pass only)."""
import pickle, sys, math, numpy as np, torch
from oscd_core.change.config import ChangeConfig
from oscd_core.change import cues as C
from oscd_core.eval.detect import scores
torch.set_num_threads(1)
name = sys.argv[1]
d = pickle.load(open(f"/work/exp/s17/dump_{name}.pkl", "rb"))
cfg = ChangeConfig.preset("cpu").cues
ext = C.get_dense_features(cfg)
sigmas = [float(s) for s in sys.argv[2].split(",")]
res = {}
for sg in sigmas:
    pw, fe = {}, {}
    for n in sorted(d["refined"]):
        img = np.asarray(d["image"][n], np.float32); ren = np.asarray(d["render"][n], np.float32)
        a, b = C._to_chw(img), C._to_chw(ren)
        c, _ = C._pixel_cue(a, b, cfg, want_ssim=False); cpix = C._normalise_pixel(c, cfg)
        ia = C.relit(a, b, cfg.feature_relight_sigma)
        if sg > 0:
            k = 2 * math.ceil(3 * sg) + 1
            ia = C._blur(ia, k, sg)
        H, W = a.shape[2:]
        fa = ext(ia[0].permute(1, 2, 0).numpy()); fb = ext(b[0].permute(1, 2, 0).numpy())
        cf = C.feature_cue(fa, fb, H, W, ext.valid_fraction(W, H), cfg.eps, floor=cfg.feature_range_floor())
        pw[n] = ((cpix + cf) > 1.0).numpy()
        fe[n] = (cf > 0.5).numpy()
    res[sg] = (scores(pw, d["gt"])["f1"], scores(fe, d["gt"])["f1"])
    print(name, sg, "pairwise F1 %.4f  feat>0.5 F1 %.4f" % res[sg], flush=True)
