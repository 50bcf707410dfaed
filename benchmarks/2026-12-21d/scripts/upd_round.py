"""Re-run round k's update of a campaign store (read only) and print the moved-object candidates.
upd_round.py STORE SITE_DIR K [overrides-json]"""
import json, logging, sys, time
from pathlib import Path
import numpy as np
from storage.store import CampaignStore
from tasks.settings import FrameSource
from tasks.update import update_round
import os
if os.environ.get("CAPTURE"):
    import torch, oscd_core.update.scene_update as SU
    _orig = SU.relocate_moved
    def _cap(*a):
        torch.save(a, os.environ["CAPTURE"]); raise SystemExit("captured")
    SU.relocate_moved = _cap
if os.environ.get("SKIP_GLOBAL"):
    import oscd_core.update.scene_update as SU
    SU.optimise_merged = lambda merged, active, images, cams, extent, cfg, nid, *a, **k: (merged, nid, None)
logging.basicConfig(level=logging.WARNING)
logging.getLogger("oscd_core.update.relocate").setLevel(logging.DEBUG)
store, site_dir, k = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
over = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
site = CampaignStore(store).site("bench-site")

view = site.at(k)
names = [str(n) for n in view.frames(k)["names"]]
refined = {n: view.masks(k, i, "refined") for i, n in enumerate(names)}
snapshot = site.repo.lookup_tag(f"round-{k-1:03d}")
t = time.time()
u = update_round(site, k, snapshot, refined, FrameSource(folder=str(site_dir / f"round_{k:03d}" / "inference_scene" / "images")),
                 {"preset": "cpu", **over})
print("seconds", round(time.time() - t, 1), "psnr held-out", u.psnr_heldout, "before", u.psnr_heldout_before)
print(json.dumps(u.info.get("moved_objects"), indent=0))
print({k2: v for k2, v in u.seconds.items()})
