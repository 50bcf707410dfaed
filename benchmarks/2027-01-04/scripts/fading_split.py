"""Where the scene update's fading comes from on one dev scene (GT masks, the `cpu` update preset, the
bench's split: every 5th frame held out): the update is run once (its PLY kept at OUT.ply, read back when
it exists), then at the survey views' pixels that no frame of the round sees (outside the changed
objects' hulls) the PSNR against the survey photos of the reference, of the updated scene, and of the
updated scene without its new Gaussians; then step 6's drop of new Gaussians over those pixels
(`unseen.unsupported_new`) screened on that scene: one pass at other thresholds, passes at 0.5, and a
rule relative to each Gaussian's weight in the round's frames.

    python fading_split.py SCENE OUT.ply [REFERENCE_CACHE]   (default /work/cache/bench_update)
"""
import sys
from pathlib import Path

import numpy as np
import torch

from oscd_core.change import SceneLayout
from oscd_core.eval.campaign import changes_hull
from oscd_core.eval.update import _load_views, _pooled_psnr, image_scores, round_changes
from oscd_core.gaussians import Gaussians
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.recon.train import TrainConfig
from oscd_core.render import blend_weights
from oscd_core.update import UpdateConfig, update_scene
from oscd_core.update.masks import resize_mask
from oscd_core.update.unseen import unseen_pixels

torch.set_num_threads(1)
scene, out = Path(sys.argv[1]), Path(sys.argv[2])
cache = Path(sys.argv[3]) if len(sys.argv) > 3 else Path("/work/cache/bench_update")
ref = Gaussians.load_ply(cache / scene.name / "reference.ply")
lay = SceneLayout.from_dir(scene)
tcfg = TrainConfig.preset("cpu")
inf = _load_views(lay.inference_images, read_colmap_model(lay.inference_model).cameras, tcfg.max_side)
gt = load_gt_masks(lay.gt_masks)
held = [i for i in range(len(inf)) if i % 5 == 0]
train = [i for i in range(len(inf)) if i % 5 != 0]
frames = [(inf[i][1], inf[i][2]) for i in train]
ev = [(inf[i][1], inf[i][2], resize_mask(gt[inf[i][0]], inf[i][2].width, inf[i][2].height)) for i in held]
rv = _load_views(lay.reference_images, read_colmap_model(lay.reference_model).cameras, tcfg.max_side)
ref_cams = [c for _, _, c in rv]
views = [(im, cam) for _, im, cam in rv]
if out.exists():
    g = Gaussians.load_ply(out)
else:
    # one pass of step 6, as until session 35 (the passes are screened below)
    cfg = UpdateConfig.preset("cpu").model_copy(update={"max_side": tcfg.max_side, "unseen_passes": 1})
    g = update_scene(ref, frames, [gt.get(inf[i][0]) for i in train], cfg, reference_cameras=ref_cams,
                     progress=False).gaussians
    g.save_ply(out)
unseen_all = unseen_pixels(ref, [c for _, c in frames], ref_cams)        # what the update sees
unseen = [u & ~changes_hull(cam, round_changes(scene)) for u, cam in zip(unseen_all, ref_cams)]  # the metric's
base = _pooled_psnr(ref, views, [unseen], "numba")[0]
new = ~torch.isin(g.ids, ref.ids)


def hits(gg):
    h = torch.zeros(len(gg))
    nm = ~torch.isin(gg.ids, ref.ids)
    for cam, u in zip(ref_cams, unseen_all):
        if u.any():
            bw = blend_weights(gg, cam)
            sel = torch.from_numpy(np.ascontiguousarray(u).reshape(-1))[bw.pixel] & nm[bw.gaussian]
            h.index_add_(0, bw.gaussian[sel], bw.weight[sel])
    return h, nm


def round_weight(gg):
    w = torch.zeros(len(gg))
    for _, cam in frames:
        bw = blend_weights(gg, cam)
        w.index_add_(0, bw.gaussian, bw.weight)
    return w


def report(label, gg):
    s = image_scores(gg, ev, "numba", with_lpips=False)
    print(f"{label}: {len(g) - len(gg)} dropped, fading {base - _pooled_psnr(gg, views, [unseen], 'numba')[0]:.3f} dB, "
          f"held-out PSNR {s['psnr']:.3f} (inside the GT masks {s['psnr_changed']:.3f}, outside "
          f"{s['psnr_unchanged']:.3f})", flush=True)


print(f"{scene.name}: {len(ref)} -> {len(g)} Gaussians, {int(new.sum())} new; fading pixels "
      f"{sum(int(u.sum()) for u in unseen)}")
report("the update (one pass of step 6 at 0.5)", g)
report("without any new Gaussian", g.select(~new))
h, nm = hits(g)
for t in (0.2, 0.1, 0.05, 0.0):
    report(f"one more pass at {t}", g.select(~(nm & (h > t))))
gg = g
for p in range(1, 21):
    h, nm = hits(gg)
    d = nm & (h > 0.5)
    if not d.any():
        break
    gg = gg.select(~d)
    report(f"passes at 0.5: {p + 1}", gg)
for r in (0.02, 0.05, 0.1, 0.3):
    gg = g
    for _ in range(20):
        h, nm = hits(gg)
        d = nm & (h > 0.5) & (h > r * round_weight(gg))
        if not d.any():
            break
        gg = gg.select(~d)
    report(f"passes at 0.5, only where above {r} x the weight in the round's frames", gg)
