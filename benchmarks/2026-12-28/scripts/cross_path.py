"""Round 1's update of a campaign store (its frames, cameras and refined masks), with UpdateConfig
overrides, then round 2 detected against it on GT poses (cpu preset): round 2's online / refined F1, its
stale-change rate (all, far) and the update's counts. usage: cross_path.py STORE SITE_DIR OUT.json 'k=v,…'"""
import json, os, sys, time
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-26/scripts"))
from pathlib import Path
import numpy as np
from common import online_round
from screen import parse
from storage import CampaignStore
from tasks.update import frame_cameras, heldout_indices, update_config
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import frames_from_folder, refine
from oscd_core.eval.campaign import far_from_changes, stale_change_rate, stale_regions
from oscd_core.eval.detect import scores
from oscd_core.io import load_gt_masks, read_colmap_model, read_image, list_images
from oscd_core.camera import Camera
from oscd_core.update import update_scene
from oscd_core.pose import PoseIndex

store, site_dir, out, tag = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4]
rows = json.loads(out.read_text()) if out.exists() else {}
site = CampaignStore(store).site("bench-site")
man_rounds = sorted(p for p in site_dir.iterdir() if p.name.startswith("round_"))
r1 = man_rounds[0]
view = site.view(round=1)
frames = view.frames(1)
names = [str(n) for n in frames["names"]]
cams = frame_cameras(frames)
usable = [i for i, c in enumerate(cams) if c is not None]
held = [usable[j] for j in heldout_indices(len(usable))]
train = [i for i in usable if i not in held]
paths = {p.stem: p for p in list_images(r1 / "inference_scene" / "images")}
images = {i: read_image(paths[Path(names[i]).stem]) for i in usable}
masks = {i: view.masks(1, i, "refined") for i in usable}
reference = site.reference_splat(round=0)
arrays, _ = site.view(round=0).pose_index()
index = PoseIndex.from_arrays(arrays)
refcams = [Camera(*(float(v) for v in intr[:4]), int(intr[4]), int(intr[5]), pose[:3, :3].copy(), pose[:3, 3].copy())
           for intr, pose in zip(index.intrinsics, index.poses)]
cfg = update_config({"preset": "cpu", **parse(tag)})
t0 = time.perf_counter()
res = update_scene(reference, [(images[i], cams[i]) for i in train], [masks[i] for i in train], cfg,
                   next_id=reference.next_id(), reference_cameras=refcams, progress=False)
secs = time.perf_counter() - t0
# round 2 against it
r2 = man_rounds[1]
poses = {Path(n).stem: c for n, c in read_colmap_model(r2 / "inference_scene" / "sparse_gt").cameras.items()}
su = {"ref": res.gaussians, "index": None, "poses": poses, "cfg": ChangeConfig.preset("cpu"),
      "frames": list(frames_from_folder(r2 / "inference_scene" / "images", next(iter(poses.values()))))}
gt = load_gt_masks(r2 / "gt_mask")
det, on = online_round(su)
ref = refine(det.state, progress=None)
stale = stale_regions(site_dir, 2)
row = {"update_s": round(secs, 1), "added": len(res.added_ids), "removed": len(res.removed_ids),
       "online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"],
       "stale_online": stale_change_rate(on, stale), "stale": stale_change_rate(ref, stale),
       "stale_far": stale_change_rate(ref, far_from_changes(stale, gt))}
rows[tag or "default"] = row
print(tag or "default", " ".join(f"{a} {b:.4f}" if isinstance(b, float) else f"{a} {b}" for a, b in row.items()), flush=True)
out.write_text(json.dumps(rows, indent=1))
