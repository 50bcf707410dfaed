"""How far colour alone can take the survey's scene on a round's frames (issue 11's held-out PSNR outside
the changes): the reference's DC colours fitted by least squares (`appearance.fit_colors`) to the bench's
20 training frames outside the dilated GT changes, CG to convergence, a small prior, no anchors; PSNR on
the bench's 5 held-out frames inside / outside the GT masks (as `oscd bench update` scores them).
usage: colour_ceiling.py SCENE PRIOR ITERATIONS…"""
import sys
from pathlib import Path
import numpy as np, torch, cv2
torch.set_num_threads(1)
from oscd_core.change import SceneLayout
from oscd_core.gaussians import Gaussians
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.update.masks import resize_mask
from oscd_core.eval.update import _load_views, image_scores
from oscd_core.update.appearance import fit_colors

scene = Path(sys.argv[1]); prior = float(sys.argv[2]); its = [int(x) for x in sys.argv[3:]]
ref = Gaussians.load_ply(Path("/work/cache/bench_update") / scene.name / "reference.ply")
lay = SceneLayout.from_dir(scene)
inf = _load_views(lay.inference_images, read_colmap_model(lay.inference_model).cameras, 320)
gt = load_gt_masks(lay.gt_masks)
held = [i for i in range(len(inf)) if i % 5 == 0]; train = [i for i in range(len(inf)) if i not in held]
gt_of = lambda i: resize_mask(gt.get(inf[i][0], np.zeros((1, 1), bool)), inf[i][2].width, inf[i][2].height)  # noqa: E731
k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (13, 13))
keep = [~cv2.dilate(gt_of(i).astype(np.uint8), k).astype(bool) for i in train]
ev = [(inf[i][1], inf[i][2], gt_of(i)) for i in held]
s = image_scores(ref, ev, "numba", with_lpips=False)
print(f"{scene.name}: reference as is: psnr {s['psnr']:.2f} in {s['psnr_changed']:.2f} out {s['psnr_unchanged']:.2f}", flush=True)
for n in its:
    fit = fit_colors(ref, torch.ones(len(ref), dtype=torch.bool), [torch.from_numpy(inf[i][1]) for i in train],
                     [inf[i][2] for i in train], keep, prior=prior, iterations=n, tolerance=1e-8)
    s = image_scores(fit.gaussians, ev, "numba", with_lpips=False)
    print(f"{scene.name}: DC fit prior {prior} {fit.iterations} CG steps (residual {fit.relative_residual:.1e}): "
          f"psnr {s['psnr']:.2f} in {s['psnr_changed']:.2f} out {s['psnr_unchanged']:.2f}", flush=True)
