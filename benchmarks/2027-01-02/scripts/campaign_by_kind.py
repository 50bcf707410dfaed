"""Recall per kind of change and precision of a campaign's refined masks, round by round, read from its
store (`oscd bench campaign --out DIR`: DIR/update, site id bench-site): the same figures as
`mv3dcd_gap.py` gives for a resurvey, for the campaign's own reference.

    python campaign_by_kind.py STORE SITE OUT.json
"""
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from mv3dcd_gap import by_kind, pr  # noqa: E402

from oscd_core.io import load_gt_masks, read_colmap_model  # noqa: E402
from oscd_core.synthetic import load_manifest  # noqa: E402
from storage import CampaignStore  # noqa: E402

store, site_dir, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
site = CampaignStore(store).site("bench-site")
m = load_manifest(site_dir)
rows = {}
for r in m["rounds"]:
    k = r["round"]
    names = [str(n) for n in site.view().frames(k)["names"]]
    masks = {Path(n).stem: site.masks(k, j, "refined") for j, n in enumerate(names)}
    gt = load_gt_masks(site_dir / r["gt_mask_dir"])
    cams = {Path(n).stem: c for n, c in read_colmap_model(site_dir / r["inference_dir"] / "sparse_gt").cameras.items()}
    rows[k] = {**pr(masks, gt), "by_kind": by_kind(masks, gt, cams, [c for c in m["changes"] if c["round"] == k])}
    print(k, f"P {rows[k]['precision']:.3f} R {rows[k]['recall']:.3f}",
          " ".join(f"{kd} {v['recall']:.2f}" for kd, v in rows[k]["by_kind"].items()), flush=True)
out.write_text(json.dumps(rows, indent=1) + "\n")
