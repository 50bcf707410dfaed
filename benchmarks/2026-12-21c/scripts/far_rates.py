"""Stale and far-stale rates per round of stored 3-round dev campaigns (refined and online masks)."""
import sys
from pathlib import Path
from oscd_core.eval.campaign import far_from_changes, stale_change_rate, stale_regions
from oscd_core.io import load_gt_masks
from storage.store import CampaignStore
import os
site_dir = Path(os.environ.get("SITE_DIR", "/work/cache/camp/site/bench_indoor_ff_s11_r3"))
root = Path(os.environ.get("CAMP_ROOT", "/work/cache/camp"))
for name in sys.argv[1:]:
    site = CampaignStore(root / name).site("bench-site")
    out = []
    for k in (2, 3):
        v = site.at(k); names = [str(n) for n in v.frames(k)["names"]]
        stale = stale_regions(site_dir, k); gt = load_gt_masks(site_dir / f"round_{k:03d}" / "gt_mask")
        far = far_from_changes(stale, gt)
        for kind in ("refined", "online"):
            masks = {n: v.masks(k, i, kind) for i, n in enumerate(names)}
            out.append(f"r{k} {kind} {100 * stale_change_rate(masks, stale):.2f}/{100 * stale_change_rate(masks, far):.2f}")
    print(name, " | ".join(out), flush=True)
