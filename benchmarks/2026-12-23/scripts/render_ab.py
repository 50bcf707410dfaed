"""Side-by-side: render_with_weights of the checkout on sys.path, per camera of a dev scene, one thread."""
import sys, time, json
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from oscd_core.change.config import ChangeConfig
from oscd_core.change.scene import SceneLayout
from oscd_core.recon.reference import build_reference
from oscd_core.io import read_colmap_model
import os
if os.environ.get('OLD'):
    sys.path.insert(0, '/work/exp/s19'); import numba_old as nb
else:
    from oscd_core.render import numba_backend as nb
from oscd_core.change.representation import ChangeView
scene = Path(sys.argv[1]); cache = Path(sys.argv[2]); t_stop = float(sys.argv[3]); out = sys.argv[4]
layout = SceneLayout.from_dir(scene, use_gt_poses=True)
ref, index = build_reference(layout.reference_images, cache / scene.name, layout.reference_model, pose=ChangeConfig.preset("cpu").pose, progress=False, train="cpu")
g = ref.gaussians
cams = list(read_colmap_model(scene / "inference_scene" / "sparse_gt").cameras.values())
kw = ({"t_stop": t_stop} if t_stop > 0 else {})
if not os.environ.get('OLD'):
    with torch.no_grad():
        kw['cov3d'] = g.covariances()
ts, res = [], []
for rep in range(3):
    for cam in cams:
        t0 = time.perf_counter()
        colors = g.colors(torch.as_tensor(cam.center, dtype=g.means.dtype), 3)
        rgb, csr = nb.render_with_weights(g, cam, colors, 3e-3, **kw)
        v = ChangeView.from_csr("", cam, torch.zeros(0), csr)
        ts.append((time.perf_counter() - t0) * 1e3)
        if rep == 0:
            res.append((rgb.numpy(), csr.crow, csr.col, csr.val))
np.save(out, np.array([r[0] for r in res]))
np.savez(out + "_w.npz", *[np.concatenate([r[1].astype(np.float64), r[2].astype(np.float64), r[3].astype(np.float64)]) for r in res])
print(json.dumps({"median_ms": float(np.median(ts[len(cams):])), "t_stop": t_stop}))
