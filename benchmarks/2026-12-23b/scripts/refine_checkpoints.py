"""Online masks, then the refined state's masks under several mask settings (side experiment).
Prints online / refined F1 per setting. Scenes: dev names or folder paths."""
import sys, os, json
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from oscd_core.change.config import ChangeConfig
from oscd_core.change.scene import SceneLayout
from oscd_core.change.online import frames_from_folder, OnlineDetector
from oscd_core.recon.reference import build_reference
from oscd_core.io import load_gt_masks
from oscd_core.eval.detect import inference_camera, scores, train_config
from oscd_core.metrics import evaluate_masks
def pr(masks, gt):
    per = evaluate_masks(masks, gt)['per_image'].values()
    tp, fp, fn = (sum(v[k] for v in per) for k in ('tp', 'fp', 'fn'))
    return round(tp / max(tp + fp, 1), 3), round(tp / max(tp + fn, 1), 3)
from oscd_core.synthetic import dev_suite
from oscd_core.change.pipeline import with_intra_op_threads
out = {}
VARIANTS = [{"cue_weight": w} for w in (0.6, 0.7, 0.75, 0.8, 0.9)]
for arg in sys.argv[2:]:
    p = Path(arg)
    if p.exists():
        scene, cache, train = p, Path("/work/cache/real_refs"), train_config("cpu", 700)
    else:
        scene, cache, train = [s for s in dev_suite() if s.name == arg][0], Path("/work/cache/bench_update"), "cpu"
    cfg = ChangeConfig.preset("cpu")
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    ref, index = build_reference(layout.reference_images, cache / scene.name, layout.reference_model,
                                 train=train, pose=cfg.pose, progress=False)
    gt = load_gt_masks(layout.gt_masks)
    intr = inference_camera(layout, ref.cameras)
    frames = list(frames_from_folder(layout.inference_images, intr))
    det = OnlineDetector(ref, index, cfg)
    res = list(det.stream(frames, sequential=True))
    om = {r.name: r.mask for r in res}
    row = {"online": scores(om, gt)["f1"], "online_pr": pr(om, gt)}
    st = det.state
    from oscd_core.change.fusion import optimise
    done = 0
    for per_view in (0, 5, 10, 25):
        n = per_view * len(st.views)
        if n > done:
            optimise(st, n - done)
        done = n
        if per_view != 25:
            mm = st.masks()
            row[f"refined steps/view {per_view}"] = scores(mm, gt)["f1"]
            row[f"pr steps/view {per_view}"] = pr(mm, gt)
    assert done == st.config.refinement_steps(len(st.views))
    base = st.config
    for v in VARIANTS:
        st.config = base.model_copy(update=v)
        mm = st.masks()
        row["refined " + json.dumps(v)] = scores(mm, gt)["f1"]
        row["pr " + json.dumps(v)] = pr(mm, gt)
    st.config = base
    out[scene.name] = row
    print(scene.name, {k: (round(x, 4) if isinstance(x, float) else x) for k, x in row.items()}, flush=True)
Path(sys.argv[1]).write_text(json.dumps(out, indent=1))
