"""Where MV3DCD beats the fused masks: precision / recall of ours (online, refined) and MV3DCD on GT poses,
and recall per kind of change inside each change's image hull ∩ GT.

    python mv3dcd_gap.py OUT.json SITE:ROUND:CACHE_ROOT ...   (ROUND 0: a one-round scene)
"""
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup  # noqa: E402

from oscd_core.change import baselines  # noqa: E402
from oscd_core.change.online import refine  # noqa: E402
from oscd_core.eval.campaign import _fit, changes_hull, round_errors  # noqa: E402
from oscd_core.io import read_colmap_model  # noqa: E402
from oscd_core.synthetic import load_manifest  # noqa: E402


def moved_overlap(masks, gt, cams, changes):
    """Recall on moved objects' GT where the hulls of their old and new places overlap, and elsewhere."""
    moved = [c for c in changes if c["kind"] == "moved"]
    out = {"overlap": [0, 0], "apart": [0, 0]}
    for n, g in gt.items():
        both = np.zeros(g.shape, bool)
        for c in moved:
            both |= changes_hull(cams[n], [{"box_before": c["box_before"]}]) & changes_hull(cams[n], [{"box_after": c["box_after"]}])
        region = changes_hull(cams[n], moved) & (g > 0)
        m = _fit(masks.get(n), g.shape)
        for key, r in (("overlap", region & both), ("apart", region & ~both)):
            out[key][0] += int((m & r).sum()); out[key][1] += int(r.sum())
    return {k: {"recall": h / max(t, 1), "gt_px": t} for k, (h, t) in out.items()}


def by_kind(masks, gt, cams, changes):
    out = {}
    for kind in sorted({c["kind"] for c in changes}):
        hit = tot = 0
        for n, g in gt.items():
            region = changes_hull(cams[n], [c for c in changes if c["kind"] == kind]) & (g > 0)
            tot += int(region.sum()); hit += int((_fit(masks.get(n), g.shape) & region).sum())
        out[kind] = {"recall": hit / max(tot, 1), "gt_px": tot}
    return out


def main():
    rows = {}
    out = Path(sys.argv[1])
    for spec in sys.argv[2:]:
        site, k, root = spec.split(":")
        site, k = Path(site), int(k)
        m = load_manifest(site)
        scene = site if k == 0 else site / m["rounds"][k - 1]["dir"]
        changes = [c for c in m["changes"] if c["round"] == max(k, 1)]
        su = scene_setup(scene, Path(root))
        det, on = online_round(su, keep_views=True)
        views = list(det.state.views)
        mv = baselines.mv3dcd_masks(det.gaussians, views, det.cues, su["cfg"], images=det.images, renders=det.renders)
        ref = refine(det.state, progress=None)
        cams = {Path(n).stem: c for n, c in read_colmap_model(scene / "inference_scene" / "sparse_gt").cameras.items()}
        gt = su["gt"]
        key = f"{site.name}:{k}"
        rows[key] = {name: {**round_errors(ms, gt), "by_kind": by_kind(ms, gt, cams, changes),
                        "moved": moved_overlap(ms, gt, cams, changes)}
                     for name, ms in (("online", on), ("refined", ref), ("mv3dcd", mv))}
        for name, r in rows[key].items():
            print(key, name, f"P {r['precision']:.3f} R {r['recall']:.3f}",
                  " ".join(f"{kd} {v['recall']:.2f}" for kd, v in r["by_kind"].items()),
              " ".join(f"moved {kd} {v['recall']:.2f} ({v['gt_px']} px)" for kd, v in r["moved"].items()), flush=True)
        out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
