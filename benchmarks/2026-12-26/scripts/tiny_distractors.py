"""usage: tiny_distractors.py OUT.json FLOOR…  or  OUT.json 'section.key=value,…'…
The tests' tiny site and its distractor-only round (the fixture's set-up), per colour_floor (or per set of
`cpu` preset overrides, session 27); TINY_ITERS: the reference's training iterations (300, the tests' fixture
until session 31, which made it 500):
online / refined flagged share of the distractor round and the change round's online / refined F1 / pairwise."""
import json, sys, numpy as np, torch
torch.set_num_threads(1)
from pathlib import Path
from oscd_core.change import SceneLayout, inference_camera
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import OnlineDetector, detect_online, frames_from_folder
from oscd_core.change.baselines import pairwise_masks
from oscd_core.io import load_gt_masks
from oscd_core.recon.reference import build_reference
from oscd_core.pose import PoseConfig
from oscd_core.recon.train import TrainConfig
from oscd_core.synthetic import cached_site, get_preset
from oscd_core.eval.detect import scores
sys.path.insert(0, str(Path(__file__).resolve().parent))
from screen import parse
site = cached_site("tiny", 1); base = get_preset("tiny")
dcfg = base.model_copy(update={"name": "tiny_indoor_ff_distractors_only", "changes": base.changes.model_copy(update={"n_changes": (0, 0)})})
dis = cached_site(dcfg, 1)
tc = TrainConfig.preset("test", iterations=int(__import__("os").environ.get("TINY_ITERS", 300)), max_side=160, holdout_every=0, init_scale=0.5)
lay = SceneLayout.from_dir(site)
ref, index = build_reference(lay.reference_images, Path(sys.argv[1]).with_suffix(".reference"), lay.reference_model, train=tc, pose=PoseConfig.preset("cpu"), progress=False)
def run(s, cfg):
    l = SceneLayout.from_dir(s); det = OnlineDetector(ref, index, cfg, keep_views=True)
    res = [r for r in detect_online(ref, index, frames_from_folder(l.inference_images, inference_camera(l, ref.cameras)), cfg, detector=det, progress=False) if r.ok]
    return det, {r.name: r.mask for r in res}, load_gt_masks(l.gt_masks)
rows = {}
for f in sys.argv[2:]:
    cfg = ChangeConfig.preset("cpu", parse(f) if "=" in f else {"cues.colour_floor": float(f)})
    det, on, gt = run(dis, cfg); pw = pairwise_masks(det.cues)
    r = [float(np.mean([m.mean() for m in x.values()])) for x in (on, det.refine(), pw)]
    det, on, gt = run(site, cfg); pw = pairwise_masks(det.cues)
    s = [scores(x, gt)["f1"] for x in (on, det.refine(), pw)]
    rows[str(float(f)) if "=" not in f else f] = {"distractors_flagged": dict(zip(("online", "refined", "pairwise"), r)),
                    "change_round_f1": dict(zip(("online", "refined", "pairwise"), s))}
    Path(sys.argv[1]).write_text(json.dumps(rows, indent=1))
    print(f"{f}: distractors online/refined/pairwise flagged {r[0]:.4f} {r[1]:.4f} {r[2]:.4f}; change round F1 {s[0]:.3f} {s[1]:.3f} {s[2]:.3f}", flush=True)
