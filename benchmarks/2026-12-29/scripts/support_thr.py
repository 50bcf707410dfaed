"""Run at 5545d66 (before the refitted C_feat became the default). Online masks under several threshold rules from one online round (the masks never feed the
fusion, so every rule sees the same state at each frame): T = T_hi − (T_hi − T_lo)·s_K per pixel, s_K
the pixel's share of R_ref weight from Gaussians that ≥ K of the views so far see (`view_support`,
as `support_views` counts it; K 0: constant T_hi). Refined masks: the refined state's masks at 0.5
united with each rule's own online masks. GT poses, cpu preset.
usage: support_thr.py OUT.json SCENE…   (SCENE: a scene folder, or 'tiny' / 'tiny_distractors')"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
import torch
from oscd_core.change.representation import ChangeState
from oscd_core.change.online import refine
from oscd_core.eval.detect import scores

RULES = [(0.475, 0.475, 0), (0.5, 0.5, 0)] + [(hi, lo, k) for hi in (0.475, 0.5) for lo in (0.425, 0.45)
                                               for k in (6, 10, 16)]
key = lambda r: f"{r[0]}/{r[1]}/K{r[2]}"  # noqa: E731


def share(st: ChangeState, i: int, k: int) -> torch.Tensor:
    v = st.views[i]
    trust = torch.clamp(st.view_support() / k, max=1.0)
    alpha = st.reference_alpha(i)
    return (v.render(trust).reshape(v.height, v.width) / alpha.clamp_min(1e-6)).clamp(0.0, 1.0)


def tiny_setup(which: str) -> dict:
    from oscd_core.change import SceneLayout, inference_camera
    from oscd_core.change.config import ChangeConfig
    from oscd_core.change.online import frames_from_folder
    from oscd_core.io import load_gt_masks
    from oscd_core.recon.reference import build_reference
    from oscd_core.pose import PoseConfig
    from oscd_core.recon.train import TrainConfig
    from oscd_core.synthetic import cached_site, get_preset
    site = cached_site("tiny", 1)
    base = get_preset("tiny")
    dcfg = base.model_copy(update={"name": "tiny_indoor_ff_distractors_only",
                                   "changes": base.changes.model_copy(update={"n_changes": (0, 0)})})
    tc = TrainConfig.preset("test", iterations=300, max_side=160, holdout_every=0, init_scale=0.5)
    lay = SceneLayout.from_dir(site)
    ref, index = build_reference(lay.reference_images, Path("/work/exp/s29/tiny.reference"), lay.reference_model,
                                 train=tc, pose=PoseConfig.preset("cpu"), progress=False)
    run_lay = SceneLayout.from_dir(cached_site(dcfg, 1) if which == "tiny_distractors" else site)
    frames = list(frames_from_folder(run_lay.inference_images, inference_camera(run_lay, ref.cameras)))
    return {"cfg": ChangeConfig.preset("cpu"), "ref": ref, "index": index, "gt": load_gt_masks(run_lay.gt_masks),
            "poses": None, "frames": frames}


def main():
    from common import scene_setup
    from oscd_core.change.online import OnlineDetector, detect_online
    out = Path(sys.argv[1])
    rows = json.loads(out.read_text()) if out.exists() else {}
    original = ChangeState.mask
    for scene in sys.argv[2:]:
        name = scene if scene.startswith("tiny") else Path(scene).name
        if name in rows:
            continue
        su = tiny_setup(scene) if scene.startswith("tiny") else scene_setup(Path(scene))
        online = {key(r): {} for r in RULES}
        t_on = su["cfg"].fusion.online_threshold()

        def mask(self, i, rule=None, threshold=None):
            if threshold is None or threshold != t_on:
                return original(self, i, rule, threshold)
            for r in RULES:
                hi, lo, k = r
                t = hi if k == 0 else hi - (hi - lo) * share(self, i, k)
                online[key(r)][self.views[i].name] = original(self, i, rule, t)
            return original(self, i, rule, threshold)

        ChangeState.mask = mask
        try:
            det = OnlineDetector(su["ref"], su["index"], su["cfg"])
            list(detect_online(su["ref"], su["index"], su["frames"], su["cfg"], detector=det, poses=su["poses"],
                               progress=False, sequential=True))
        finally:
            ChangeState.mask = original
        st = det.state
        refine(st, progress=None)
        state_masks = st.masks()
        gt = su["gt"]
        row = {}
        for r in RULES:
            on = online[key(r)]
            ref = {n: m | on[n] for n, m in state_masks.items()}
            row[key(r)] = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"],
                           "flag_online": float(np.mean([m.mean() for m in on.values()])),
                           "flag_refined": float(np.mean([m.mean() for m in ref.values()]))}
        rows[name] = row
        print(name, " | ".join(f"{k} {v['online']:.4f}/{v['refined']:.4f} ({v['flag_online']*100:.2f}%)"
                               for k, v in row.items()), flush=True)
        out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
