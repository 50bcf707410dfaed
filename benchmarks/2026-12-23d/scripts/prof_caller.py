"""Where the online loop's calling thread goes (cues, fusion, mask) on one dev scene: GT poses,
320x240, one thread, the `cpu` preset; each part timed alone over the 25 frames, medians in ms."""
import os, sys, time
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import scene_setup            # noqa: E402
from pathlib import Path
import numpy as np, torch
from oscd_core.change import cues as C
from oscd_core.change.fusion import fuse_frame, loss_and_grad_sparse, adam_update
from oscd_core.change.online import OnlineDetector
from oscd_core.change.snap import edge_guide, snap_mask
from oscd_core.change.representation import supported_regions

s = scene_setup(Path(sys.argv[1]))
cfg = s["cfg"]
det = OnlineDetector(s["ref"], s["index"], cfg)
T = {}


def tic(k, t0):
    T.setdefault(k, []).append((time.perf_counter() - t0) * 1e3)


cams = s["poses"]
for f in s["frames"]:
    p = det.localise_frame(f, cams[f.name])
    p = det.render_frame(p)
    cc = cfg.cues
    a, b = C._to_chw(p.image), C._to_chw(p.rendered)
    t0 = time.perf_counter(); c, _ = C._pixel_cue(a, b, cc, want_ssim=False); cpix = C._normalise_pixel(c, cc); tic("cues: pixel cue", t0)
    t0 = time.perf_counter(); ia = C.relit(a, b, cc.feature_relight_sigma)[0].permute(1, 2, 0).numpy(); tic("cues: relit", t0)
    ib = b[0].permute(1, 2, 0).numpy()
    t0 = time.perf_counter(); fa = det.features(ia); tic("cues: XFeat frame", t0)
    t0 = time.perf_counter(); fb = det.features(ib); tic("cues: XFeat render", t0)
    H, W = a.shape[2:]
    t0 = time.perf_counter(); C.feature_cue(fa, fb, H, W, det.features.valid_fraction(W, H), cc.eps, floor=cc.feature_range_floor()); tic("cues: feature cue", t0)
    t0 = time.perf_counter(); edge_guide(p.image, p.rendered); tic("cues: edge guide", t0)
    t0 = time.perf_counter(); p = det.cue_frame(p); tic("cues (stage)", t0)
    st = det.state
    st.add_view(p.view)
    v = p.view
    t0 = time.perf_counter(); loss_and_grad_sparse(v, st.d, st.config, None); tic("fusion: one loss+grad", t0)
    t0 = time.perf_counter(); W_, WT = v.matrices(); torch.mv(W_, st.d[:v.n_gaussians].contiguous()); tic("fusion: one W.x", t0)
    t0 = time.perf_counter(); torch.mv(WT, torch.ones(v.n_pixels)); tic("fusion: one WT.g", t0)
    t0 = time.perf_counter(); fuse_frame(st, cfg.fusion.n_iter); tic("fusion (16 steps)", t0)
    i = len(st.views) - 1
    t0 = time.perf_counter(); mask = st.mask(i); tic("mask (stage)", t0)
    t0 = time.perf_counter(); st.reference_alpha(i); tic("mask: reference alpha", t0)
    t0 = time.perf_counter(); st.change_map(i); tic("mask: change map", t0)
    raw = mask
    t0 = time.perf_counter(); supported_regions(raw, v.cue.reshape(v.height, v.width).numpy() > 0.9, 20); tic("mask: supported regions", t0)
    r = max(1, round(cfg.fusion.snap_radius * max(v.height, v.width)))
    t0 = time.perf_counter(); snap_mask(raw, v.guide, r, cfg.fusion.snap_eps); tic("mask: snap", t0)
for k, v in T.items():
    print(f"{k:28s} {np.median(v[2:]):8.2f}")
