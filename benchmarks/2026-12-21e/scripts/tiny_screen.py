import sys, json, numpy as np, torch
from pathlib import Path
from oscd_core.change import SceneLayout, inference_camera, ChangeConfig, OnlineDetector
from oscd_core.change.online import detect_online, frames_from_folder
from oscd_core.recon.reference import build_reference
from oscd_core.pose import PoseConfig
from oscd_core.recon.train import TrainConfig
from oscd_core.synthetic import cached_site, get_preset
from oscd_core.io import load_gt_masks
from oscd_core.eval.detect import scores
torch.set_num_threads(1)
site = cached_site("tiny", 1)
base = get_preset("tiny")
dcfg = base.model_copy(update={"name": "tiny_indoor_ff_distractors_only", "changes": base.changes.model_copy(update={"n_changes": (0, 0)})})
dis = cached_site(dcfg, 1)
tc = TrainConfig.preset("test", iterations=300, max_side=160, holdout_every=0, init_scale=0.5)
lay = SceneLayout.from_dir(site)
ref, index = build_reference(lay.reference_images, "/work/cache/tiny_ref", lay.reference_model, train=tc, pose=PoseConfig.preset("cpu"), progress=False)
for sig in [float(x) for x in sys.argv[1].split(",")]:
    cfg = ChangeConfig.preset("cpu", {"cues.feature_relight_sigma": sig})
    out = {}
    for name, s in (("site", site), ("distractors", dis)):
        L = SceneLayout.from_dir(s)
        det = OnlineDetector(ref, index, cfg, keep_views=True)
        res = list(detect_online(ref, index, frames_from_folder(L.inference_images, inference_camera(L, ref.cameras)), cfg, detector=det, progress=False))
        on = {r.name: r.mask for r in res if r.mask is not None}
        rf = det.refine(800) if name == "distractors" else det.refine()
        pair = {n: (c.combined > 1.0).numpy() for n, c in det.cues.items()}
        if name == "site":
            gt = load_gt_masks(L.gt_masks)
            out[name] = {"online": scores(on, gt)["f1"], "refined": scores(rf, gt)["f1"], "pairwise": scores(pair, gt)["f1"]}
        else:
            f = lambda d: float(np.mean([m.mean() for m in d.values()]) * 100)
            out[name] = {"online": f(on), "refined": f(rf), "pairwise": f(pair)}
    print(sig, json.dumps(out), flush=True)
