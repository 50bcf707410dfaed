"""Set-up shared by this session's side scripts: a scene's cached reference, GT inference poses and
frames (the screens), its detector and 320×240 cameras (the render A/Bs), and the consensus step."""
from pathlib import Path

import numpy as np
import torch

from oscd_core.change.config import ChangeConfig
from oscd_core.change.densify import effective_render, effective_transpose
from oscd_core.change.fusion import adam_update
from oscd_core.change.online import OnlineDetector, frames_from_folder
from oscd_core.change.scene import SceneLayout
from oscd_core.eval.detect import train_config
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.recon.reference import build_reference

torch.set_num_threads(1)


def scene_setup(scene: Path, cache_root: Path | None = None, overrides: dict | None = None) -> dict:
    """The `cpu` preset, the cached reference (dev: /work/cache/bench_update, 1500 iterations; lund_door
    sites: /work/cache/real_refs, 700; a long site, `<cache>/long/<scene>_n<N>`, its scene's; `cache_root`:
    another cache, e.g. the held-out suite's), GT masks, GT inference poses and the frames. `overrides`:
    settings over the preset for the detection ({"fusion.n_iter": 4}, strings as `parse_assignments`
    gives them too); the reference and its pose index are always the preset's."""
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    cfg = ChangeConfig.preset("cpu")
    real = "lund" in scene.name
    name = scene.name.rsplit("_n", 1)[0] if scene.parent.name == "long" else scene.name
    root = cache_root or Path("/work/cache/real_refs" if real else "/work/cache/bench_update")
    cache = Path(root) / name
    ref, index = build_reference(layout.reference_images, cache, layout.reference_model,
                                 train=train_config("cpu", 700) if real else "cpu", pose=cfg.pose, progress=False)
    gt = load_gt_masks(layout.gt_masks) if layout.gt_masks is not None else None
    model = read_colmap_model(scene / "inference_scene" / "sparse_gt")
    poses = {Path(n).stem: c for n, c in model.cameras.items()}
    frames = list(frames_from_folder(layout.inference_images, next(iter(poses.values()))))
    if overrides:
        cfg = ChangeConfig.preset("cpu", overrides)
    return {"cfg": cfg, "ref": ref, "index": index, "gt": gt, "poses": poses, "frames": frames}


def frame_and_render(su: dict, i: int = 10):
    """Frame i of a `scene_setup` and the reference rendered at its GT pose, at the frame's size
    (H×W×3 numpy in [0, 1]): the input of the cue-cost scripts."""
    from oscd_core.render import rasterize

    f = su["frames"][i]
    cam = su["poses"][Path(f.name).stem]
    with torch.no_grad():
        ren = rasterize(su["ref"].gaussians, cam.resized(f.image.shape[1], f.image.shape[0])).color.clamp(0, 1).numpy()
    return f, ren


def render_setup(scene: Path):
    """(detector, its `cpu` preset, the inference GT cameras at 320×240) of a dev scene."""
    s = scene_setup(scene)
    cams = [c.resized(320, 240) if c.width != 320 else c for c in s["poses"].values()]
    return OnlineDetector(s["ref"], s["index"], s["cfg"]), s["cfg"], cams


def l2_step(s, i):
    """One Adam step of the least-squares consensus ½·mean((m − C/2)²) at view i."""
    cfg = s.config
    v = s.views[i]
    x = cfg.value_offset + cfg.value_scale * s.d
    m = effective_render(v, x.clamp_min(0.0), s.split_matrices(i))
    inside = (m >= 0.0) & (m <= 1.0)
    target = (0.5 * v.cue).clamp(0.0, 1.0)
    g_m = 2.0 * (m.clamp(0, 1) - target) * inside / m.numel()
    g = effective_transpose(v, g_m, s.d.numel(), s.split_matrices(i)) * cfg.value_scale * (x >= 0.0)
    adam_update(s, g)


def run(s, k, step, seed=1):
    """k steps per view of `step`, views drawn uniformly (own generator)."""
    rng = np.random.default_rng(seed)
    for i in rng.integers(0, len(s.views), size=k * len(s.views)):
        step(s, int(i))
    return s


def online_round(su: dict, keep_views: bool = False):
    """One sequential online round of a `scene_setup` on its GT poses: (detector, online masks by frame);
    `keep_views`: the detector keeps each frame's image, render and cues (the baselines need them)."""
    from oscd_core.change.online import detect_online

    det = OnlineDetector(su["ref"], su["index"], su["cfg"], keep_views=keep_views)
    online = {r.name: r.mask for r in detect_online(su["ref"], su["index"], su["frames"], su["cfg"], detector=det,
                                                    poses=su["poses"], progress=False, sequential=True)}
    return det, online


def refined_round(scene: Path, record_cues: bool = False, before_refine=None) -> dict:
    """One sequential online round of a scene on its GT poses (`scene_setup`, the `cpu` preset), then the
    preset's refinement (`online.refine`) of its state. The `scene_setup` dict plus "state", "names" (frame
    order), "online" and "refined" masks by frame, "m_online" / "m_refined": the fused change map m of each
    frame before and after refinement, with `record_cues` "cues": each frame's `ChangeCues.numpy()`, and with
    `before_refine` (a function of the state) "before": what it returned just before refinement."""
    import oscd_core.change.online as online_module

    su = scene_setup(scene)
    recorded, compute = [], online_module.compute_cues
    if record_cues:
        online_module.compute_cues = lambda *a, **k: recorded.append(compute(*a, **k)) or recorded[-1]
    try:
        det, on = online_round(su)
    finally:
        online_module.compute_cues = compute
    st = det.state
    names = [v.name for v in st.views]
    m_on = {v.name: st.change_map(i).numpy() for i, v in enumerate(st.views)}
    before = before_refine(st) if before_refine is not None else None
    ref = online_module.refine(st, progress=None)
    m_ref = {v.name: st.change_map(i).numpy() for i, v in enumerate(st.views)}
    out = {**su, "state": st, "names": names, "online": on, "refined": ref, "m_online": m_on, "m_refined": m_ref,
           "before": before}
    if record_cues:   # the warm-up's cues come first; the frames' are the last len(names)
        out["cues"] = [c.numpy() for c in recorded if c.pixel.shape[0] > 10][-len(names):]
    return out


def tiny_sites(ref_dir: Path):
    """The tests' tiny site (seed 1), its distractor-only round and the tests' fixture reference (500
    iterations at 160 px, cached in `ref_dir`): (site, distractor site, reference, pose index)."""
    from oscd_core.recon.train import TrainConfig
    from oscd_core.synthetic import cached_site, get_preset

    site = cached_site("tiny", 1)
    base = get_preset("tiny")
    dis = cached_site(base.model_copy(update={"name": "tiny_indoor_ff_distractors_only",
                                              "changes": base.changes.model_copy(update={"n_changes": (0, 0)})}), 1)
    tc = TrainConfig.preset("test", iterations=500, max_side=160, holdout_every=0, init_scale=0.5)
    lay = SceneLayout.from_dir(site)
    ref, index = build_reference(lay.reference_images, Path(ref_dir), lay.reference_model, train=tc, pose="cpu",
                                 progress=False)
    return site, dis, ref, index
