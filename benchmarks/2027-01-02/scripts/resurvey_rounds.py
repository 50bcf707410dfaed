"""Rounds 2.. of a `--resurvey` site against their resurveys: the ceiling a scene update can give each round.

Each round folder of a site written by `oscd synth --rounds N --resurvey` is a scene of its own (the survey
retaken on the state the round before left). Its reference is the one `oscd bench detect --scene <round>
--cache CACHE` trained (read from CACHE/<round>). Per round: online and refined F1 on localised poses (as
the campaign runs), and the campaign's stale-change rates (in all and far from the round's own changes).

    python resurvey_rounds.py SITE CACHE OUT.json
"""
import json
import sys
from pathlib import Path

import torch

from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder
from oscd_core.change.scene import SceneLayout, inference_camera
from oscd_core.eval.campaign import far_from_changes, stale_change_rate, stale_change_rate_by_kind, stale_regions
from oscd_core.eval.detect import scores
from oscd_core.io import load_gt_masks
from oscd_core.recon.reference import build_reference
from oscd_core.synthetic import load_manifest

torch.set_num_threads(1)
site, cache, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
cfg = ChangeConfig.preset("cpu")
rows = []
for r in load_manifest(site)["rounds"]:
    if "reference_dir" not in r:
        continue
    k, rdir = r["round"], site / r["dir"]
    lay = SceneLayout.from_dir(rdir, use_gt_poses=True)
    ref, index = build_reference(lay.reference_images, cache / rdir.name, lay.reference_model, train="cpu",
                                 pose=cfg.pose, progress=False)
    det = OnlineDetector(ref, index, cfg)
    res = list(detect_online(ref, index, frames_from_folder(lay.inference_images, inference_camera(lay, ref.cameras)),
                             cfg, detector=det, progress=False))
    online = {x.name: x.mask for x in res}
    refined = det.refine(None)
    gt = load_gt_masks(lay.gt_masks)
    stale = stale_regions(site, k)
    row = {"round": k, "f1": scores(refined, gt)["f1"], "f1_online": scores(online, gt)["f1"],
           "localised": sum(x.ok for x in res), "frames": len(res),
           "stale_rate": stale_change_rate(refined, stale),
           "stale_far_rate": stale_change_rate(refined, far_from_changes(stale, gt)),
           "stale_rate_online": stale_change_rate(online, stale),
           "stale_by_kind": stale_change_rate_by_kind(refined, site, k)}
    rows.append(row)
    print(json.dumps(row), flush=True)
out.write_text(json.dumps({"site": str(site), "rounds": rows}, indent=1) + "\n")
