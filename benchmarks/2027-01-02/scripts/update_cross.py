"""Round K's scene update of a campaign store re-run with UpdateConfig overrides, judged off its own path:
(1) the updated scene at the survey's cameras against round K+1's resurvey (the survey retaken on the state
round K left; `oscd synth --resurvey`), PSNR after a per-image affine colour match (the update follows round
K's light, the resurvey has the survey's), over all pixels and inside the image hulls of round K's changes;
(2) round K+1 detected against it on GT poses (cpu preset): online / refined F1, precision, recall, the
stale-change rates.

    python update_cross.py STORE SITE_DIR K OUT.json 'key=value,…'   (STORE: `oscd bench campaign` DIR/update)
"""
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-26/scripts"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import online_round  # noqa: E402
from screen import parse  # noqa: E402

from oscd_core.change.config import ChangeConfig  # noqa: E402
from oscd_core.change.online import frames_from_folder, refine  # noqa: E402
from oscd_core.eval.campaign import (changes_hull, far_from_changes, round_errors, stale_change_rate,  # noqa: E402
                                     stale_regions)
from oscd_core.eval.detect import scores  # noqa: E402
from oscd_core.io import load_gt_masks, read_colmap_model, read_image  # noqa: E402
from oscd_core.metrics import psnr  # noqa: E402
from oscd_core.render import rasterize  # noqa: E402
from oscd_core.synthetic import load_manifest  # noqa: E402
from storage import CampaignStore  # noqa: E402
from tasks.settings import FrameSource  # noqa: E402
from tasks.store import reference_snapshot  # noqa: E402
from tasks.update import update_round  # noqa: E402

torch.set_num_threads(1)


def off_path(gaussians, resurvey: Path, changes) -> dict:
    """Mean PSNR (all pixels; inside the changes' hulls) of `gaussians` at the resurvey's cameras."""
    model = read_colmap_model(resurvey / "sparse_gt")
    all_db, in_db = [], []
    for name, cam in sorted(model.cameras.items()):
        img = np.asarray(read_image(resurvey / "images" / name), np.float64)
        img = img / 255.0 if img.max() > 1.5 else img
        with torch.no_grad():
            ren = rasterize(gaussians, cam).color.clamp(0, 1).numpy().astype(np.float64)
        # a 3×4 affine colour map (not the update's per-channel gain + bias): the round's white balance mixes channels
        X = np.concatenate([ren.reshape(-1, 3), np.ones((ren.shape[0] * ren.shape[1], 1))], 1)
        A, *_ = np.linalg.lstsq(X, img.reshape(-1, 3), rcond=None)
        matched = np.clip(X @ A, 0, 1).reshape(img.shape)
        all_db.append(psnr(matched, img))
        hull = changes_hull(cam, changes)
        if hull.sum() > 50:
            in_db.append(psnr(matched[hull], img[hull]))
    return {"psnr_offpath": float(np.mean(all_db)), "psnr_offpath_changed": float(np.mean(in_db)) if in_db else None}


def main():
    store, site_dir, k, out, tag = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4]), sys.argv[5]
    rows = json.loads(out.read_text()) if out.exists() else {}
    key = tag or "default"
    m = load_manifest(site_dir)
    rk, rnext = (site_dir / m["rounds"][i]["dir"] for i in (k - 1, k))
    site = CampaignStore(store).site("bench-site")
    view = site.view(round=k)
    names = [str(n) for n in view.frames(k)["names"]]
    refined = {n: view.masks(k, i, "refined") for i, n in enumerate(names)}
    if tag in ("stored", "survey"):       # the campaign's own update as committed; the survey (no update)
        g, row = site.reference_splat(round=k if tag == "stored" else 0), {}
    else:
        upd = update_round(site, k, reference_snapshot(site, k), refined,
                           FrameSource(folder=str(rk / "inference_scene" / "images")), {"preset": "cpu", **parse(tag)})
        g = upd.gaussians
        row = {"update_s": round(upd.seconds["total"], 1), "added": upd.added, "removed": upd.removed,
               "psnr_heldout": upd.psnr_heldout}
    row.update(off_path(g, rnext / "reference_scene", [c for c in m["changes"] if c["round"] == k]))
    poses = {Path(n).stem: c for n, c in read_colmap_model(rnext / "inference_scene" / "sparse_gt").cameras.items()}
    su = {"ref": g, "index": None, "poses": poses, "cfg": ChangeConfig.preset("cpu"),
          "frames": list(frames_from_folder(rnext / "inference_scene" / "images", next(iter(poses.values()))))}
    gt = load_gt_masks(rnext / "gt_mask")
    det, on = online_round(su)
    ref = refine(det.state, progress=None)
    stale = stale_regions(site_dir, k + 1)
    q = round_errors(ref, gt)
    row.update({"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"], "precision": q["precision"],
                "recall": q["recall"], "stale": stale_change_rate(ref, stale),
                "stale_far": stale_change_rate(ref, far_from_changes(stale, gt))})
    rows[key] = row
    print(key, " ".join(f"{a} {b:.4f}" if isinstance(b, float) else f"{a} {b}" for a, b in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
