"""A suite's change-free rounds: each scene regenerated with no changes (distractors only: a moved light,
exposure, white balance, gamma) and compared against that scene's cached reference (the same survey),
GT poses, the `cpu` preset: pixels flagged online, refined and by pairwise (issue 13 item 2's bounds:
1 % online, 2 % refined).
usage: changefree_suite.py SUITE CACHE OUT.json   (CACHE: where `oscd bench detect` cached the references)"""
import json, sys
from pathlib import Path

import numpy as np
import torch

from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder, refine
from oscd_core.change.scene import SceneLayout
from oscd_core.eval.detect import train_config
from oscd_core.io import read_colmap_model
from oscd_core.recon.reference import build_reference
from oscd_core.synthetic import SUITES, cached_site, get_preset

torch.set_num_threads(1)
suite, cache, out = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
rows = json.loads(out.read_text()) if out.exists() else {}
cfg = ChangeConfig.preset("cpu")
for preset, seed in SUITES[suite]:
    base = get_preset(preset)
    scene = f"{base.name}_s{seed}"
    if scene in rows:
        continue
    site = cached_site(base.model_copy(update={"name": base.name + "_nochange",
                                               "changes": base.changes.model_copy(update={"n_changes": (0, 0)})}), seed)
    link = cache / site.name        # the change-free site's survey is its scene's: share the cached reference
    if not link.exists():
        link.symlink_to(cache / scene)
    layout = SceneLayout.from_dir(site, use_gt_poses=True)
    ref, index = build_reference(layout.reference_images, link, layout.reference_model, train=train_config("cpu"),
                                 pose=cfg.pose, progress=False)
    model = read_colmap_model(site / "inference_scene" / "sparse_gt")
    poses = {Path(n).stem: c for n, c in model.cameras.items()}
    frames = list(frames_from_folder(layout.inference_images, next(iter(poses.values()))))
    det = OnlineDetector(ref, index, cfg)
    on = {r.name: r.mask for r in detect_online(ref, index, frames, cfg, detector=det, poses=poses, progress=False,
                                                 sequential=True)}
    pw = {v.name: (v.cue.reshape(v.height, v.width) > cfg.baselines.pairwise_threshold).numpy() for v in det.state.views}
    refined = refine(det.state, progress=None)
    share = lambda ms: float(np.mean([np.asarray(m).mean() for m in ms.values()]))   # noqa: E731
    rows[scene] = {"flagged_online": share(on), "flagged_refined": share(refined), "flagged_pairwise": share(pw)}
    print(scene, " ".join(f"{k} {100 * v:.2f} %" for k, v in rows[scene].items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
