"""Oracle: the GT motion of each moved object applied to the removed reference Gaussians in its box; L1 triple."""
import json, sys
from pathlib import Path
import numpy as np, torch
from scipy.spatial import cKDTree
from oscd_core.gaussians import Gaussians
from oscd_core.gaussians import typical_spacing as _spacing
from oscd_core.update.relocate import _l1, fit_rigid, floor_plane, _turn
torch.set_num_threads(1)
args = torch.load(sys.argv[1], weights_only=False)
reference, removed, new, images, cams, targets, extent, cfg, nid = args
site_dir = Path(sys.argv[2]); k = int(sys.argv[3])
m = json.loads((site_dir / "manifest.json").read_text())
rm = reference.means.numpy().astype(np.float64); nm = new.means.numpy().astype(np.float64)
eps = cfg.relocate_link * _spacing(rm)
up, _ = floor_plane(cams); print("up", up.round(3), "eps", eps)
kept = reference.select(~removed)
frames = [i for i, t in enumerate(targets) if t.any()]
frames = [frames[int(j)] for j in np.linspace(0, len(frames) - 1, 8).round()]
def inbox(p, b, pad=0.02):
    lo = np.array(b["min"]) - pad; hi = np.array(b["max"]) + pad; lo[2] = max(lo[2], 0.02)
    return ((p >= lo) & (p <= hi)).all(1)
for c in m["rounds"][k - 1]["changes"]:
    if c["kind"] != "moved": continue
    rows = np.flatnonzero(inbox(rm, c["box_before"]) & removed.numpy())
    p = c["params"]; a = np.radians(p["yaw_delta_deg"])
    ctr = (np.array(c["box_before"]["min"]) + np.array(c["box_before"]["max"])) / 2
    R = _turn(np.array([0, 0, 1.0]), a); T = np.array(p["translation"])
    # rotation about the object's own vertical axis through its box centre (approximately)
    t = ctr + T - R @ ctr
    moved = reference.select(torch.as_tensor(rows)).transformed(R, t)
    d, _ = cKDTree(moved.means.numpy().astype(np.float64)).query(nm)
    cov = torch.as_tensor(d <= eps); rest = new.select(~cov)
    (lm, lr, lw), n = _l1([Gaussians.concat([kept, rest, moved]), Gaussians.concat([kept, new]), Gaussians.concat([kept, rest])],
                          [moved, new.select(cov)], images, cams, targets, frames, cfg.backend)
    # and the ICP fit from the GT centroid start
    Rf, tf, rms = fit_rigid(rm[rows], nm[np.linalg.norm(nm - (R @ rm[rows].mean(0) + t), axis=1) <= 1.0], up, R @ rm[rows].mean(0) + t)[0]
    ang = np.degrees(np.arccos(np.clip((np.trace(Rf @ R.T) - 1) / 2, -1, 1)))
    print(c["object_name"], p, "rows", len(rows), "covered new", int(cov.sum()), f"L1 moved {lm:.4f} rebuilt {lr:.4f} without {lw:.4f}",
          f"explained {(lw-lm)/max(lw-lr,1e-9):.2f}", f"| ICP from GT start: rot err {ang:.1f} deg, centroid err {np.linalg.norm((Rf@rm[rows].mean(0)+tf)-(R@rm[rows].mean(0)+t)):.3f} rms {rms:.4f}")
