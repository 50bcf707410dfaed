"""Object-level completion of the masks with 3D segments of R_ref: off-floor reference Gaussians linked
within eps (and, optionally, a colour difference), each pixel labelled by its dominant Gaussian's segment;
a segment whose pixels are flagged at least t over all views of the round is flagged whole.
usage: fill3d.py OUT.json SCENE[:CACHE_ROOT] …"""
import json, os, sys, time
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from common import online_round, scene_setup
from oscd_core.change.online import refine
from oscd_core.eval.detect import scores
from oscd_core.gaussians import sh_to_rgb, typical_spacing
from oscd_core.update.relocate import floor_plane

T = (0.3, 0.4, 0.5, 0.6)
SEG = {"xyz": None, "rgb0.1": 0.1, "rgb0.2": 0.2}


def segments(ref, cams, link=1.5, colour=None, n_min=50, max_share=0.1):
    g = ref.gaussians
    pts = g.means.detach().numpy().astype(np.float64)
    rgb = sh_to_rgb(g.sh[:, 0]).clamp(0, 1).detach().numpy()
    eps = link * typical_spacing(pts)
    up, floor = floor_plane(cams, pts, eps)
    off = np.ones(len(pts), bool) if floor is None else np.abs(pts @ up - floor) > 0.5 * eps
    idx = np.flatnonzero(off)
    pairs = cKDTree(pts[idx]).query_pairs(eps, output_type="ndarray")
    if colour is not None:
        pairs = pairs[np.abs(rgb[idx[pairs[:, 0]]] - rgb[idx[pairs[:, 1]]]).max(1) <= colour]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(idx), len(idx)))
    lab = connected_components(graph, directed=False)[1]
    size = np.bincount(lab)
    ok = (size >= n_min) & (size <= max_share * len(pts))
    out = np.full(len(pts), -1, np.int64)
    keep = ok[lab]
    _, dense = np.unique(lab[keep], return_inverse=True)
    out[idx[keep]] = dense
    return out, {"segments": int(ok.sum()), "share_in_segments": float(keep.sum() / len(pts)),
                 "floor": floor is not None}


def pixel_labels(view, seg, min_w=0.25):
    """The segment of each pixel's dominant Gaussian (H×W; `segments.pixel_segments`)."""
    from oscd_core.change.segments import pixel_segments

    return pixel_segments(view, seg.astype(np.int32), min_w).astype(np.int64).reshape(view.height, view.width)


def fill(masks, labels, t):
    n = max((l.max() for l in labels.values()), default=-1) + 1
    if n <= 0:
        return masks
    hit, tot = np.zeros(n), np.zeros(n)
    for k, m in masks.items():
        l = labels[k]
        s = l >= 0
        tot += np.bincount(l[s], minlength=n)
        hit += np.bincount(l[s & m], minlength=n)
    take = hit >= t * np.maximum(tot, 1)
    take &= hit > 0
    out = {}
    for k, m in masks.items():
        l = labels[k]
        out[k] = m | ((l >= 0) & take[np.maximum(l, 0)])
    return out


def raw_round(spec: str):
    """One online round of SCENE[:CACHE_ROOT] (GT poses, `cpu` preset with the completion off, as when these
    screens ran): (scene_setup dict, detector, online masks, refined masks)."""
    from oscd_core.change.config import ChangeConfig

    scene, _, root = spec.partition(":")
    su = scene_setup(Path(scene), Path(root) if root else None)
    su["cfg"] = ChangeConfig.preset("cpu", {"fusion.segment_fill": None})
    det, on = online_round(su)
    return su, det, on, refine(det.state, progress=None)


def main():
    out = Path(sys.argv[1])
    rows = json.loads(out.read_text()) if out.exists() else {}
    for spec in sys.argv[2:]:
        scene, _, root = spec.partition(":")
        scene = Path(scene)
        key = scene.name if scene.name not in ("round_002", "round_003") else f"{scene.parent.name}/{scene.name}"
        if key in rows:
            continue
        t0 = time.time()
        su, det, on, ref = raw_round(spec)
        st = det.state
        gt = su["gt"]
        row = {"base": {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"],
                        "flag_online": float(np.mean([m.mean() for m in on.values()]))}}
        for sname, colour in SEG.items():
            seg, info = segments(su["ref"], list(su["poses"].values()), colour=colour)
            labels = {v.name: pixel_labels(v, seg) for v in st.views}
            row[sname + "/info"] = info
            for t in T:
                o, r = fill(on, labels, t), fill(ref, labels, t)
                row[f"{sname}/t{t}"] = {"online": scores(o, gt)["f1"], "refined": scores(r, gt)["f1"],
                                        "flag_online": float(np.mean([m.mean() for m in o.values()]))}
        row["seconds"] = time.time() - t0
        rows[key] = row
        print(key, " | ".join(f"{k} {v['online']:.4f}/{v['refined']:.4f}" for k, v in row.items()
                              if isinstance(v, dict) and "online" in v), flush=True)
        out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
