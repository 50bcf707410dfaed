"""Change detection on a scene folder and its benchmark (METHOD.md §3, §4, §6, §7; issue 5).

`detect_scene` is `oscd detect`: the reference stage (cached), the online detector over
the inference images, refinement, masks/poses/timings (and the evaluation) on disk.
`bench_scene` is one scene of `oscd bench detect`: online / refined / offline / the three
baselines / the `fused_cue` variant on the same poses and cues, the FPS and per-module
breakdown, the sparse-vs-autograd fusion speed, the n_iter sweep and the fraction of
pixels flagged. `bench_summary` averages scenes. All return plain dicts.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ..change import OnlineDetector, SceneLayout, baselines, detect_online, frames_from_folder, inference_camera
from ..change.config import ChangeConfig
from ..change.fusion import fusion_step, optimise
from ..change.online import MODULES, FrameResult, refine, replay_online
from ..change.pipeline import intra_op_threads
from ..change.representation import ChangeState
from ..errors import InputError
from ..io import load_gt_masks
from ..metrics import evaluate_masks, timing_summary
from ..recon.reference import build_reference
from ..recon.train import TrainConfig
from ..render.numba_backend import numba_available, numba_threads

log = logging.getLogger(__name__)

#: the n_iter values of the speed/accuracy sweep
SWEEP = (2, 4, 8, 16, 32)
SCORE_KEYS = ("miou", "f1", "pooled_iou", "pooled_f1", "n_images", "n_missing")


def train_config(preset: str, iterations: int | None = None, init_scale: float | None = None) -> TrainConfig:
    """The 3DGS training settings of the reference: a named preset, optionally with a
    shorter schedule (densification over the first 3/4, every 50 iterations) and another
    initial Gaussian size."""
    over: dict[str, Any] = {} if init_scale is None else {"init_scale": init_scale}
    if iterations is not None:
        over.update(iterations=iterations, densify_from=min(100, iterations // 4),
                    densify_until=iterations * 3 // 4, densify_every=50)
    return TrainConfig.preset(preset, **over)


def scores(pred: Mapping[str, np.ndarray | None], gt: Mapping[str, np.ndarray]) -> dict:
    """The summary scores of `metrics.evaluate_masks` (a missing frame is an empty mask)."""
    s = evaluate_masks(pred, gt)
    return {k: s[k] for k in SCORE_KEYS}


def flagged_fraction(masks: Mapping[str, np.ndarray | None], names: list[str], shape: tuple[int, int]) -> float:
    """Fraction of pixels flagged as changed over all frames `names` (a frame without a
    mask counts as `shape`, unflagged)."""
    flagged = total = 0
    for n in names:
        m = masks.get(n)
        if m is None:
            total += shape[0] * shape[1]
        else:
            flagged += int(np.count_nonzero(m))
            total += m.size
    return flagged / total if total else 0.0


def _write_mask(path: Path, mask: np.ndarray | None, shape: tuple[int, int]) -> None:
    m = np.zeros(shape, bool) if mask is None else mask
    if not cv2.imwrite(str(path), (m.astype(np.uint8) * 255)):
        raise InputError(f"cannot write {path}: check the output folder is writable")


def _mask_shape(results: list[FrameResult], intr) -> tuple[int, int]:
    shape = next((r.mask.shape for r in results if r.mask is not None), None)
    if shape is not None:
        return shape
    cam = next(iter(intr.values())) if isinstance(intr, dict) else intr
    return cam.height, cam.width


def detect_scene(scene: str | Path, out: str | Path, config: ChangeConfig, train: TrainConfig,
                 colmap: str | Path | None = None, reference_ply: str | Path | None = None, gt_poses: bool = False,
                 refine_steps: int | None = None, on_skipped: Callable[[FrameResult], None] | None = None) -> dict:
    """`oscd detect`: writes change_mask/, change_mask_refined/, poses.json, timings.json
    (and evaluation.json when the scene has gt_mask/) under `out`, the reference cache in
    `out/cache`. Returns {"timings": ..., "evaluation": ...}. `on_skipped` is told of every
    frame that got no mask."""
    out = Path(out)
    layout = SceneLayout.from_dir(scene, colmap, use_gt_poses=gt_poses)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ref, index = build_reference(layout.reference_images, out / "cache", layout.reference_model,
                                 sfm="gpu" if config.pose.features.device == "cuda" else "cpu", train=train,
                                 pose=config.pose, reference_ply=reference_ply)
    setup_s = time.perf_counter() - t0
    intr = inference_camera(layout, ref.cameras)
    det = OnlineDetector(ref, index, config)
    (out / "change_mask").mkdir(exist_ok=True)
    (out / "change_mask_refined").mkdir(exist_ok=True)
    results: list[FrameResult] = []
    t0 = time.perf_counter()
    for r in detect_online(ref, index, frames_from_folder(layout.inference_images, intr), config, detector=det):
        results.append(r)
        if r.mask is not None:
            _write_mask(out / "change_mask" / f"{r.name}.png", r.mask, r.mask.shape)
        elif on_skipped is not None:
            on_skipped(r)
    online_s = time.perf_counter() - t0
    if not results:
        raise InputError(f"no images in {layout.inference_images}")
    online = {r.name: r.mask for r in results}
    t0 = time.perf_counter()
    refined = det.refine(refine_steps)
    refine_s = time.perf_counter() - t0
    shape = _mask_shape(results, intr)
    for r in results:   # unlocalised / unreadable frames get an empty mask file, reported in poses.json
        if r.mask is None:
            _write_mask(out / "change_mask" / f"{r.name}.png", None, shape)
        _write_mask(out / "change_mask_refined" / f"{r.name}.png", refined.get(r.name), shape)
    (out / "poses.json").write_text(json.dumps([r.to_dict() for r in results], indent=1))
    ok = [r for r in results if r.ok]
    timing = {"setup_s": setup_s, "online_s": online_s, "refine_s": refine_s, "frames": len(results),
              "localised": len(ok), "fps": len(results) / online_s if online_s else None,
              "breakdown_ms": timing_summary([r.timings_ms for r in ok], MODULES)}
    (out / "timings.json").write_text(json.dumps(timing, indent=1))
    summary: dict[str, Any] = {"timings": timing}
    if layout.gt_masks is not None:
        gt = load_gt_masks(layout.gt_masks)
        summary["evaluation"] = {"online": scores(online, gt), "refined": scores(refined, gt)}
        (out / "evaluation.json").write_text(json.dumps(summary["evaluation"], indent=1))
    return summary


def time_fusion(state: ChangeState, n_steps: int, backend: str) -> tuple[float, float, float]:
    """(sparse s/step, autograd s/step, max |Δloss|) for the same steps on the same views;
    the autograd path re-rasterises R_change with `backend` at every step."""
    rng = np.random.default_rng(0)
    idx = [int(rng.integers(0, len(state.views))) for _ in range(n_steps)]
    res = {}
    for path in ("sparse", "autograd"):
        st = state.fork()
        st.reset()
        t0 = time.perf_counter()
        losses = [fusion_step(st, i, path, backend) for i in idx]
        res[path] = ((time.perf_counter() - t0) / n_steps, losses)
    dl = float(np.max(np.abs(np.array(res["sparse"][1]) - np.array(res["autograd"][1]))))
    return res["sparse"][0], res["autograd"][0], dl


def available_cores(n_threads: int = 2, seconds: float = 0.2) -> float:
    """The cores this process gets now (the machine may be shared): `n_threads` threads of
    single-threaded torch matrix products against one thread's rate (≈ 2 on a free 2-core
    machine, ≈ 1 when other jobs keep a core busy)."""
    a = torch.randn(256, 256)

    def work(n: int) -> None:
        with intra_op_threads(1):
            for _ in range(n):
                a @ a

    with intra_op_threads(1):
        t0 = time.perf_counter()
        work(20)
        n = max(20, int(20 * seconds / max(time.perf_counter() - t0, 1e-6)))
        t0 = time.perf_counter()
        work(n)
        one = time.perf_counter() - t0
    threads = [threading.Thread(target=work, args=(n,)) for _ in range(n_threads)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return n_threads * one / (time.perf_counter() - t0)


def pipeline_bound_fps(breakdown_ms: Mapping[str, float], workers: int = 1, cores: int = 2) -> float:
    """The pipelined loop's FPS bound from a sequential breakdown: every stage runs in any of
    the `workers` + 1 threads but fusion + mask, which run in the calling thread one frame
    after the other, so a frame takes the longer of its total work over the threads the cores
    can run at once and its fusion + mask (no overheads: a model)."""
    total = sum(breakdown_ms[k] for k in ("descriptors", "retrieval", "pose", "render", "cues", "fusion", "mask"))
    per_frame = max(total / max(1, min(cores, workers + 1)), breakdown_ms["fusion"] + breakdown_ms["mask"])
    return 1e3 / per_frame if per_frame > 0 else float("inf")


def run_loop(det: OnlineDetector, frames: list, sequential: bool) -> tuple[list[FrameResult], dict]:
    """One online round of `det` over `frames` (in RAM, so reads are not timed) through the
    sequential or the pipelined loop: its results and wall-clock figures (FPS of the loop as
    a whole: the pipelined loop's module times overlap), the process's CPU time per frame
    and, when it started, the 1-minute load average and the cores this process got
    (`available_cores`: the machine may be shared)."""
    load, cores = os.getloadavg()[0], available_cores()
    t0, c0 = time.perf_counter(), time.process_time()
    results = list(det.stream(frames, sequential=sequential))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = max(1, len(results))
    return results, {"fps": len(results) / wall if wall else None, "wall_s": wall, "cpu_ms_per_frame": cpu / n * 1e3,
                     "load_avg_1min": load, "available_cores": cores}


def compare_loops(ref, index, config: ChangeConfig, frames: list, gt: Mapping[str, np.ndarray], camera=None,
                  repeats: int = 1) -> tuple[OnlineDetector, list[FrameResult], dict]:
    """The sequential and the pipelined online loop on the same frames, alternately `repeats`
    times each (sequential first), each run with a fresh detector warmed up at `camera`:
    per loop the median FPS (and every run's), CPU ms per frame, the per-module breakdown
    and the online scores; the ratio of the median FPS; whether every run gave the first
    run's masks bit for bit. Returns the detector (it kept its views) and the results of the
    last run of the configured loop (`config.loop.sequential`), and the figures."""
    runs: dict[str, list] = {"sequential": [], "pipelined": []}
    first, identical, kept = None, True, None
    main = "sequential" if config.loop.sequential else "pipelined"
    for _ in range(max(1, repeats)):
        for name in runs:
            kept = None if name == main else kept   # at most two detectors (≈ 27 MB per view each) alive
            det = OnlineDetector(ref, index, config, keep_views=name == main)
            if camera is not None:
                det.warm_up(camera)
            results, fig = run_loop(det, frames, name == "sequential")
            masks = [r.mask for r in results]
            first = masks if first is None else first
            identical &= len(masks) == len(first) and all(
                (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
                for a, b in zip(first, masks))
            fig["breakdown_ms"] = timing_summary([r.timings_ms for r in results if r.ok], MODULES)
            fig["online"] = scores({r.name: r.mask for r in results}, gt)
            fig["non_fusion_s"] = sum(v for r in results for k, v in r.timings_ms.items() if k != "fusion") / 1e3
            runs[name].append(fig)
            if name == main:
                kept = (det, results)
            del det, results
    out: dict[str, Any] = {}
    for name, figs in runs.items():
        fps = [f["fps"] for f in figs]
        mid = figs[int(np.argsort(fps)[len(fps) // 2])]     # the median run (the upper one of an even count)
        out[name] = {**mid, "fps": float(np.median(fps)), "fps_runs": fps,
                     "load_avg_1min_runs": [f["load_avg_1min"] for f in figs],
                     "available_cores_runs": [f["available_cores"] for f in figs]}
    out["speedup"] = out["pipelined"]["fps"] / out["sequential"]["fps"]
    out["masks_identical"] = bool(identical)
    out["repeats"] = max(1, repeats)
    loop = config.loop
    out["pipelined_bound_fps_2_cores"] = pipeline_bound_fps(out["sequential"]["breakdown_ms"], loop.workers)
    out["settings"] = {"workers": loop.workers, "threads": loop.threads,
                       "in_flight": loop.in_flight, "torch_threads": torch.get_num_threads(),
                       "numba_threads": numba_threads(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}
    return kept[0], kept[1], out


def bench_scene(scene: str | Path, cache: str | Path, config: ChangeConfig, train: TrainConfig,
                refine_steps: int | None = None, offline_steps: int | None = None, speed_steps: int = 8,
                loop_repeats: int = 1) -> dict:
    """One scene of the change-detection benchmark (GT poses of the reference, GT masks).
    The reference is cached in `cache/<scene name>`. The online round runs through both
    loops (`compare_loops`, `loop_repeats` times each); the configured one gives the scores."""
    scene = Path(scene)
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    if layout.gt_masks is None:
        raise InputError(f"{scene} has no gt_mask/ folder: the benchmark needs ground-truth masks")
    t0 = time.perf_counter()
    ref, index = build_reference(layout.reference_images, Path(cache) / scene.name, layout.reference_model,
                                 train=train, pose=config.pose)
    setup_s = time.perf_counter() - t0
    gt = load_gt_masks(layout.gt_masks)
    intr = inference_camera(layout, ref.cameras)
    frames = list(frames_from_folder(layout.inference_images, intr))   # read before timing: I/O excluded
    cam0 = next(iter(ref.cameras.values())).resized(frames[0].camera.width, frames[0].camera.height) \
        if frames and ref.cameras else None
    # both online loops on the same frames; the configured one's detector (it kept its views:
    # the baselines need them) serves the rest of the benchmark
    det, results, loops = compare_loops(ref, index, config, frames, gt, cam0, loop_repeats)
    ok = [r for r in results if r.ok]
    names = [r.name for r in results]
    shape = _mask_shape(results, intr)
    online = {r.name: r.mask for r in results}
    main = "sequential" if config.loop.sequential else "pipelined"
    out: dict[str, Any] = {"scene": scene.name, "frames": len(results), "localised": len(ok), "setup_s": setup_s,
                           "n_gaussians": len(ref.gaussians), "reference": ref.info, "fps": loops[main]["fps"],
                           "breakdown_ms": loops[main]["breakdown_ms"], "loops": loops,
                           "fps_sequential": loops["sequential"]["fps"], "fps_pipelined": loops["pipelined"]["fps"],
                           "pipeline_speedup": loops["speedup"]}
    out["online"] = scores(online, gt)
    out["memory"] = memory_figures(det)
    state0 = det.state.fork()
    t0 = time.perf_counter()
    refined = det.refine(refine_steps)
    out["refined"] = scores(refined, gt)
    out["refine_s"] = time.perf_counter() - t0
    out["flagged_fraction"] = {"online": flagged_fraction(online, names, shape),
                               "refined": flagged_fraction(refined, names, shape)}
    # the other mask rule (a variant): the same fusion runs, masks thresholded by the other rule
    other = other_rule(config.fusion.mask_rule)
    segments = det.state.segments
    variant, _, _ = replay_online(det.gaussians, state0.views, config, rule=other, segments=segments)
    out["variants"] = {f"online_{other}": scores(variant, gt),
                       f"refined_{other}": scores(det.state.complete_masks(det.state.masks(other)), gt)}
    if config.fusion.segment_fill is not None and config.fusion.refine_keeps_online:   # the same masks, not completed
        out["variants"]["online_no_segment_fill"] = scores(state0.kept_online_masks(), gt)
        out["variants"]["refined_no_segment_fill"] = scores(det.state.refined_masks(whole_segments=False), gt)
    # the paper's configuration (`paper` preset: its cues, mask rule and refinement) on the same poses
    out["paper"] = paper_on_same_views(det, state0.views, gt, names, shape)
    off = ChangeState.create(det.gaussians, config.fusion)
    off.views, off.segments = list(state0.views), segments
    t0 = time.perf_counter()
    optimise(off, config.fusion.offline_budget(len(off.views)) if offline_steps is None else offline_steps,
             progress="offline fusion")
    out["offline"] = scores(off.complete_masks(off.masks()), gt)
    out["offline_s"] = time.perf_counter() - t0
    cams = {r.name: r.camera for r in ok}
    out["baselines"] = {
        "mv3dcd": scores(baselines.mv3dcd_masks(det.gaussians, state0.views, det.cues, config, images=det.images,
                                                renders=det.renders), gt),
        "pairwise": scores(baselines.pairwise_masks(det.cues, config.baselines), gt),
        "nearest": scores(baselines.nearest_masks(det.images, cams, ref.cameras, ref.images, config), gt),
    }
    # fusion speed: autograd rasteriser path vs sparse path, the same steps
    if state0.views and speed_steps > 0:
        backend = "numba" if numba_available() else "torch"   # the fastest differentiable CPU rasteriser
        ts, ta, dl = time_fusion(state0, speed_steps, backend)
        out["fusion_ms_per_step"] = {"sparse": ts * 1e3, "autograd": ta * 1e3, "max_loss_diff": dl,
                                     "autograd_backend": backend}
        out["fusion_speedup"] = ta / ts
    # n_iter sweep: same poses and cues, fusion re-run; FPS = frames / (measured non-fusion time + fusion time)
    # of the sequential loop (the pipelined loop's module times overlap)
    non_fusion_s = loops["sequential"]["non_fusion_s"]
    out["sweep"] = {}
    for n in SWEEP:
        masks, fs, _ = replay_online(det.gaussians, state0.views, config, n_iter=n, segments=segments)
        out["sweep"][str(n)] = {"f1": scores(masks, gt)["f1"], "fps": len(results) / (non_fusion_s + fs)}
    return out


def other_rule(rule: str) -> str:
    """The mask rule the benchmark reports beside the configured one."""
    return "fused" if rule == "fused_cue" else "fused_cue"


def paper_on_same_views(det: OnlineDetector, views: list, gt: Mapping[str, np.ndarray], names: list[str],
                        shape: tuple[int, int]) -> dict:
    """The `paper` preset (its cues, 'fused' mask rule, refinement budget) on the poses and
    sparse weights of `det`'s round (which kept its frames and renders): online and refined
    scores and flagged fractions."""
    import copy

    from ..change.cues import compute_cues, get_dense_features

    paper = ChangeConfig.preset("paper", {"fusion.hot_views": 0})
    feats = get_dense_features(paper.cues)
    pviews = []
    for v in views:
        v.matrices()                                    # read back when spilled
        pv = copy.copy(v)
        pv._cache = None
        pv.cue = compute_cues(det.images[v.name], det.renders[v.name], paper.cues, feats).combined.reshape(-1).float()
        pviews.append(pv)
    online, _, st = replay_online(det.gaussians, pviews, paper)
    refined = refine(st, progress="refining (paper preset)")
    return {"online": scores(online, gt), "refined": scores(refined, gt),
            "flagged_fraction": {"online": flagged_fraction(online, names, shape),
                                 "refined": flagged_fraction(refined, names, shape)}}


def peak_rss_bytes() -> int:
    """The process's peak resident set so far (VmHWM), in bytes."""
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def rss_bytes() -> int:
    """The process's resident set now, in bytes."""
    import os

    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def memory_figures(det: OnlineDetector) -> dict:
    """The per-frame memory budget of a detector after a round: peak RSS, bytes per kept
    view (cue + W + Wᵀ: in RAM while hot, on the scratch disk once spilled), the views in
    RAM and on disk, and what `keep_views` adds per frame."""
    views = det.state.views
    cache = det.state.cache
    per_view = [v._nbytes for v in views if v._nbytes] or [0]
    hot = sum(v.hot for v in views)
    kept = 0
    if det.keep_views and det.images:
        n0 = next(iter(det.images))
        c = det.cues[n0]
        kept = det.images[n0].nbytes + det.renders[n0].nbytes + sum(
            t.numel() * t.element_size() for t in (c.pixel, c.feature, c.combined, c.ssim, c.colour) if t is not None)
    return {"peak_rss_bytes": peak_rss_bytes(), "rss_bytes": rss_bytes(), "views": len(views),
            "bytes_per_view": float(np.mean(per_view)), "nnz_per_view": float(np.mean([v.nnz for v in views] or [0])),
            "hot_views": hot, "hot_views_limit": det.config.fusion.hot_views,
            "views_in_ram_bytes": int(sum(v._nbytes for v in views if v.hot)),
            "spilled_bytes": int(cache.stats["bytes_written"]) if cache is not None else 0,
            "spill": dict(cache.stats) if cache is not None else {}, "keep_views_bytes_per_frame": int(kept)}


def _generate_long_site(preset: str, seed: int, out: Path, n: int) -> None:
    from ..synthetic import generate_site

    generate_site(preset, seed, out, inference_views=n)


def long_site(scene: str | Path, n: int, root: str | Path) -> Path:
    """The long-round variant of a synthetic scene (same preset and seed, its inspection path
    captured with `n` views, same changes) under `root/long/`, generated when missing, in a
    child process (so that the generator's memory is not in the benchmark's peak RSS)."""
    import multiprocessing

    from ..synthetic import load_manifest
    from ..synthetic.generate import GENERATOR_VERSION

    m = load_manifest(scene)
    path = Path(root) / "long" / f"{Path(scene).name}_n{n}"
    try:
        lm = load_manifest(path)
        ok = (lm.get("inference_views") == n and lm.get("seed") == m["seed"] and lm.get("preset") == m["preset"]
              and lm.get("generator_version") == GENERATOR_VERSION)
    except (InputError, ValueError, OSError):
        ok = False
    if not ok:
        log.info("generating the %d-view round of %s in %s", n, Path(scene).name, path)
        proc = multiprocessing.get_context("spawn").Process(target=_generate_long_site,
                                                           args=(m["preset"], int(m["seed"]), path, n))
        proc.start()
        proc.join()
        if proc.exitcode != 0:
            raise InputError(f"generating the {n}-view round of {scene} failed (exit code {proc.exitcode})")
    return path


def _run_round(det: OnlineDetector, frames, every: int = 10) -> tuple[list[FrameResult], list[float], list[int]]:
    """`det.stream` over `frames` (read lazily, the configured loop): results, seconds per
    frame (the interval between consecutive results, the read included where it is not
    overlapped), RSS sampled every `every` frames."""
    results, secs, rss = [], [], []
    t0 = time.perf_counter()
    for i, r in enumerate(det.stream(frames)):
        results.append(r)
        t1 = time.perf_counter()
        secs.append(t1 - t0)
        if i % every == 0:
            rss.append(rss_bytes())
        t0 = time.perf_counter()
    return results, secs, rss


def _warm_detector(ref, index, config: ChangeConfig, intr) -> OnlineDetector:
    """A fresh detector, warmed up at the round's frame size (`intr`: the round's camera, or
    cameras by frame, whose sizes then come with the frames)."""
    det = OnlineDetector(ref, index, config)
    cam0 = next(iter(ref.cameras.values()))
    det.warm_up(cam0.resized(intr.width, intr.height) if not isinstance(intr, dict) else cam0)
    return det


def fresh_window_fps(ref, index, config: ChangeConfig, site: Path, windows: dict[str, list[str]],
                     repeats: int = 2) -> dict[str, float]:
    """FPS of each window's frames (by name) run as a round of their own (a fresh detector:
    nothing before them in the round), windows alternated `repeats` times so that a shared
    machine's drift falls on all alike: per window 1 / the median seconds per frame over
    all runs. The long round's window FPS over this one is what the round's length costs,
    whatever the window's views cost to render and fuse."""
    lay = SceneLayout.from_dir(site, use_gt_poses=True)
    intr = inference_camera(lay, ref.cameras)
    secs: dict[str, list[float]] = {k: [] for k in windows}
    for _ in range(repeats):
        for key, names in windows.items():
            det = _warm_detector(ref, index, config, intr)
            _, s, _ = _run_round(det, frames_from_folder(lay.inference_images, intr, only=set(names)))
            secs[key] += s
            del det
    return {k: 1.0 / float(np.median(v)) for k, v in secs.items()}


def bench_long(scene: str | Path, cache: str | Path, config: ChangeConfig, train: TrainConfig, n: int,
               refine_steps: int | None = None, window: int = 100) -> dict:
    """`oscd bench detect --long N` (issue 13): the scene's 25-frame round, then a round of
    `n` frames along the same path with the same changes (synthetic tool, `long_site`),
    with the same reference and detector settings: peak RSS, FPS over the first and last
    `window` frames, F1 online and refined, vs the short round's figures.

    The last/first FPS ratio mixes three things: what the round's length costs, what the
    two windows' views cost (they see different parts of the path), and how fast the shared
    machine ran at the two times. The views' share comes from a control, both windows' frames
    again as rounds of their own, alternated (`fresh_window_fps`: `fps_view_ratio`); the
    machine's from a clock, XFeat's pass, whose work per frame does not depend on the round
    (`clock_last_over_first`, its median ms in the last window over the first). `fps_growth`
    is the ratio with both taken out: 1 when the loop does not slow as the round grows."""
    scene = Path(scene)
    long_path = long_site(scene, n, cache)
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    ref, index = build_reference(layout.reference_images, Path(cache) / scene.name, layout.reference_model,
                                 train=train, pose=config.pose)
    out: dict[str, Any] = {"scene": scene.name, "long_site": str(long_path), "frames": n, "window": window,
                           "n_gaussians": len(ref.gaussians), "hot_views": config.fusion.hot_views}
    for key, site in (("short", scene), ("long", long_path)):
        lay = SceneLayout.from_dir(site, use_gt_poses=True)
        intr = inference_camera(lay, ref.cameras)
        det = _warm_detector(ref, index, config, intr)
        rss0 = rss_bytes()
        t0 = time.perf_counter()
        results, secs, rss = _run_round(det, frames_from_folder(lay.inference_images, intr))
        wall = time.perf_counter() - t0
        online = {r.name: r.mask for r in results}
        ok = [r for r in results if r.ok]
        w = min(window, len(secs))
        row: dict[str, Any] = {"frames": len(results), "localised": len(ok), "fps": len(results) / sum(secs),
                               # per window: 1 / the median seconds per frame (a shared machine's stalls
                               # move the mean of one window by ±12 %), and the window's mean rate
                               "wall_s": wall, "fps_first": 1.0 / float(np.median(secs[:w])),
                               "fps_last": 1.0 / float(np.median(secs[-w:])),
                               "fps_first_mean": w / sum(secs[:w]), "fps_last_mean": w / sum(secs[-w:]),
                               "breakdown_ms": timing_summary([r.timings_ms for r in ok], MODULES),
                               "breakdown_ms_first": timing_summary([r.timings_ms for r in ok[:w]], MODULES),
                               "breakdown_ms_last": timing_summary([r.timings_ms for r in ok[-w:]], MODULES),
                               # the machine's clock: XFeat's pass over a frame of fixed size does the
                               # same work whatever the round holds (median ms per window)
                               "clock_ms_first": float(np.median([r.timings_ms["descriptors"] for r in ok[:w]])),
                               "clock_ms_last": float(np.median([r.timings_ms["descriptors"] for r in ok[-w:]])),
                               "rss_after_warm_up_bytes": rss0, "rss_max_sampled_bytes": max(rss or [0])}
        row["memory"] = memory_figures(det)
        t0 = time.perf_counter()
        refined = det.refine(refine_steps)
        row["refine_s"] = time.perf_counter() - t0
        row["memory_after_refine"] = memory_figures(det)
        gt = load_gt_masks(lay.gt_masks)
        row["online"] = scores(online, gt)
        row["refined"] = scores(refined, gt)
        out[key] = row
        if key == "long":
            names = [r.name for r in results]
            windows = {"first": names[:w], "last": names[-w:]}
        del det, results, online, refined, gt
    s, lg = out["short"], out["long"]
    out["peak_rss_bytes"] = peak_rss_bytes()
    out["fps_last_over_first"] = lg["fps_last"] / lg["fps_first"]
    out["fps_last_over_first_mean"] = lg["fps_last_mean"] / lg["fps_first_mean"]
    fresh = fresh_window_fps(ref, index, config, long_path, windows)
    out["fps_fresh_windows"] = fresh
    out["fps_view_ratio"] = fresh["last"] / fresh["first"]
    # the machine's speed moves by ±25 % within one round here: the last window's FPS as at the
    # first window's clock, over what the last window's views cost in a round of their own
    out["clock_last_over_first"] = lg["clock_ms_last"] / lg["clock_ms_first"]
    out["fps_growth"] = out["fps_last_over_first"] * out["clock_last_over_first"] / out["fps_view_ratio"]
    out["f1_delta"] = {k: lg[k]["f1"] - s[k]["f1"] for k in ("online", "refined")}
    out["targets"] = {"peak_rss_le_3GB": out["peak_rss_bytes"] <= 3e9,
                      "fps_last_ge_0.9_first": out["fps_last_over_first"] >= 0.9,
                      "fps_growth_ge_0.9": out["fps_growth"] >= 0.9,
                      "f1_within_0.02": all(abs(v) <= 0.02 for v in out["f1_delta"].values())}
    return out


def bench_summary(scenes: list[dict]) -> dict:
    """Means over scenes of every score, FPS, breakdown, speedup, sweep and flagged fraction."""
    def m(get):
        vals = [get(s) for s in scenes]
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    out: dict[str, Any] = {k: {"miou": m(lambda s, k=k: s[k]["miou"]), "f1": m(lambda s, k=k: s[k]["f1"])}
                           for k in ("online", "refined", "offline")}
    out["baselines"] = {b: {"miou": m(lambda s, b=b: s["baselines"][b]["miou"]),
                            "f1": m(lambda s, b=b: s["baselines"][b]["f1"])} for b in ("mv3dcd", "pairwise", "nearest")}
    variants = list(scenes[0].get("variants", {})) if scenes else []
    out["variants"] = {v: {"miou": m(lambda s, v=v: s.get("variants", {}).get(v, {}).get("miou")),
                           "f1": m(lambda s, v=v: s.get("variants", {}).get(v, {}).get("f1"))} for v in variants}
    out["paper"] = {k: {"miou": m(lambda s, k=k: s.get("paper", {}).get(k, {}).get("miou")),
                        "f1": m(lambda s, k=k: s.get("paper", {}).get(k, {}).get("f1"))} for k in ("online", "refined")}
    out["paper"]["flagged_fraction"] = {k: m(lambda s, k=k: s.get("paper", {}).get("flagged_fraction", {}).get(k))
                                        for k in ("online", "refined")}
    out["flagged_fraction"] = {k: m(lambda s, k=k: s.get("flagged_fraction", {}).get(k)) for k in ("online", "refined")}
    out["fps"] = m(lambda s: s["fps"])
    out["loops"] = loops_summary(scenes)
    # the per-frame memory budget: the largest peak RSS, the mean bytes of a kept view
    out["memory"] = {"peak_rss_bytes": max((s["memory"]["peak_rss_bytes"] for s in scenes if "memory" in s),
                                           default=None),
                     "bytes_per_view": m(lambda s: s.get("memory", {}).get("bytes_per_view")),
                     "nnz_per_view": m(lambda s: s.get("memory", {}).get("nnz_per_view"))}
    out["fusion_speedup"] = m(lambda s: s.get("fusion_speedup"))
    mods = scenes[0]["breakdown_ms"].keys() if scenes else []
    out["breakdown_ms"] = {k: m(lambda s, k=k: s["breakdown_ms"][k]) for k in mods}
    out["sweep"] = {n: {"f1": m(lambda s, n=n: s["sweep"][n]["f1"]), "fps": m(lambda s, n=n: s["sweep"][n]["fps"])}
                    for n in (scenes[0]["sweep"] if scenes else {})}
    return out


def loops_summary(scenes: list[dict]) -> dict:
    """The two online loops over scenes: per loop the mean and median (over scenes) of the
    FPS, the mean breakdown and online F1; the median of the per-scene FPS ratios; whether
    every scene gave identical masks."""
    rows = [s["loops"] for s in scenes if "loops" in s]
    if not rows:
        return {}
    out: dict[str, Any] = {}
    for name in ("sequential", "pipelined"):
        fps = [r[name]["fps"] for r in rows]
        mods = rows[0][name]["breakdown_ms"]
        out[name] = {"fps_mean": float(np.mean(fps)), "fps_median": float(np.median(fps)),
                     "cpu_ms_per_frame": float(np.mean([r[name]["cpu_ms_per_frame"] for r in rows])),
                     "breakdown_ms": {k: float(np.mean([r[name]["breakdown_ms"][k] for r in rows])) for k in mods},
                     "f1": float(np.mean([r[name]["online"]["f1"] for r in rows])),
                     "miou": float(np.mean([r[name]["online"]["miou"] for r in rows]))}
    out["speedup_median"] = float(np.median([r["speedup"] for r in rows]))
    out["speedup_of_medians"] = out["pipelined"]["fps_median"] / out["sequential"]["fps_median"]
    out["masks_identical"] = all(r["masks_identical"] for r in rows)
    out["pipelined_bound_fps_2_cores_median"] = float(np.median([r["pipelined_bound_fps_2_cores"] for r in rows]))
    for key in ("load_avg_1min", "available_cores"):
        vals = [x for r in rows for name in ("sequential", "pipelined") for x in r[name][f"{key}_runs"]]
        out[key] = {"min": float(min(vals)), "median": float(np.median(vals)), "max": float(max(vals))}
    return out


def bench_document(scenes: list[dict], settings: Mapping[str, Any]) -> dict:
    """The JSON document of `oscd bench detect`: scenes by name, their mean, the headline
    numbers at the top level, the settings (with the resolved change config)."""
    mean = bench_summary(scenes)
    return {"scenes": {r["scene"]: r for r in scenes}, "mean": mean,
            **{k: mean[k] for k in ("fps", "breakdown_ms", "memory", "fusion_speedup", "sweep", "loops")},
            "settings": {**settings, "n_scenes": len(scenes)}}
