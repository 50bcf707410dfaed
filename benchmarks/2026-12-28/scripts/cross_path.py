"""Round 1's update of a campaign store (`tasks.update.update_round`: its frames, cameras and refined
masks), with UpdateConfig overrides, then round 2 detected against it on GT poses (cpu preset): round 2's
online / refined F1, its stale-change rate (all, far) and the update's counts.
usage: cross_path.py STORE SITE_DIR OUT.json 'k=v,…'"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-26/scripts"))
from pathlib import Path
from common import online_round
from screen import parse
from storage import CampaignStore
from tasks.settings import FrameSource
from tasks.store import reference_snapshot
from tasks.update import update_round
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import frames_from_folder, refine
from oscd_core.eval.campaign import far_from_changes, stale_change_rate, stale_regions
from oscd_core.eval.detect import scores
from oscd_core.io import load_gt_masks, read_colmap_model

store, site_dir, out, tag = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4]
rows = json.loads(out.read_text()) if out.exists() else {}
site = CampaignStore(store).site("bench-site")
r1, r2 = sorted(p for p in site_dir.iterdir() if p.name.startswith("round_"))[:2]
# round 1's update as the campaign's update stage runs it: its refined masks, frames and held-out frame
view = site.view(round=1)
names = [str(n) for n in view.frames(1)["names"]]
refined = {n: view.masks(1, i, "refined") for i, n in enumerate(names)}
upd = update_round(site, 1, reference_snapshot(site, 1), refined,
                   FrameSource(folder=str(r1 / "inference_scene" / "images")), {"preset": "cpu", **parse(tag)})
# round 2 against it
poses = {Path(n).stem: c for n, c in read_colmap_model(r2 / "inference_scene" / "sparse_gt").cameras.items()}
su = {"ref": upd.gaussians, "index": None, "poses": poses, "cfg": ChangeConfig.preset("cpu"),
      "frames": list(frames_from_folder(r2 / "inference_scene" / "images", next(iter(poses.values()))))}
gt = load_gt_masks(r2 / "gt_mask")
det, on = online_round(su)
ref = refine(det.state, progress=None)
stale = stale_regions(site_dir, 2)
row = {"update_s": round(upd.seconds["total"], 1), "added": upd.added, "removed": upd.removed,
       "online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"],
       "stale_online": stale_change_rate(on, stale), "stale": stale_change_rate(ref, stale),
       "stale_far": stale_change_rate(ref, far_from_changes(stale, gt))}
rows[tag or "default"] = row
print(tag or "default", " ".join(f"{a} {b:.4f}" if isinstance(b, float) else f"{a} {b}" for a, b in row.items()), flush=True)
out.write_text(json.dumps(rows, indent=1))
