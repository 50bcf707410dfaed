"""`oscd detect` and `oscd bench detect`: online change detection on a scene folder and
its benchmark on the synthetic dev suite (issue 5; METHOD.md §3, §4, §6, §7).

`oscd detect SCENE --out DIR` builds (or loads from DIR/cache) the reference 3DGS and
pose index, streams the inference images through the online detector with a
progress bar, refines, and writes change_mask/, change_mask_refined/, poses.json,
timings.json and — when gt_mask/ exists — evaluation.json. `oscd bench detect`
scores online / refined / offline / the three baselines per scene, the FPS and the
per-module breakdown, the sparse-vs-autograd fusion speedup and the n_iter sweep.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from oscd_core.errors import InputError

log = logging.getLogger(__name__)

SWEEP = (2, 4, 8, 16, 32)


def _write_mask(path: Path, mask: np.ndarray | None, shape: tuple[int, int]) -> None:
    import cv2

    m = np.zeros(shape, bool) if mask is None else mask
    if not cv2.imwrite(str(path), (m.astype(np.uint8) * 255)):
        raise InputError(f"cannot write {path}: check the output folder is writable")


def _scores(pred, gt) -> dict:
    from oscd_core.metrics import evaluate_masks

    s = evaluate_masks(pred, gt)
    return {k: s[k] for k in ("miou", "f1", "pooled_iou", "pooled_f1", "n_images", "n_missing")}


def parse_cue_options(items: list[str] | None) -> dict:
    """`--cue KEY=VALUE` options → CueConfig overrides (validated by `_config`)."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise InputError(f"--cue {item!r}: expected KEY=VALUE, e.g. --cue pixel_cue=l1_dssim")
        out[key.strip()] = value.strip()
    return out


def _config(preset: str, iters: int | None, feature: str | None, keep_cues: bool = False, cue: dict | None = None):
    from pydantic import ValidationError

    from oscd_core.change import ChangeConfig
    from oscd_core.change.config import CueConfig

    cfg = ChangeConfig.preset(preset)
    if iters is not None:
        cfg = cfg.with_fusion(n_iter=iters)
    over = dict(cue or {})
    if feature is not None:
        over["feature"] = feature
    if over:
        unknown = sorted(set(over) - set(CueConfig.model_fields))
        if unknown:
            raise InputError(f"--cue: unknown setting(s) {unknown}; choose from {sorted(CueConfig.model_fields)}")
        try:
            cues = CueConfig.model_validate({**cfg.cues.model_dump(), **over})
        except ValidationError as exc:
            raise InputError(f"--cue: {exc.errors()[0]['loc'][0]}: {exc.errors()[0]['msg']}") from None
        cfg = cfg.model_copy(update={"cues": cues})
    if keep_cues:
        cfg = cfg.model_copy(update={"keep_cues": True})
    return cfg


def train_config(preset: str, iterations: int | None = None, init_scale: float | None = None):
    """The 3DGS training settings of the reference: a named preset, optionally with a
    shorter schedule (densification over the first 3/4, every 50 iterations) and another
    initial Gaussian size."""
    from oscd_core.recon.train import TrainConfig

    over = {} if init_scale is None else {"init_scale": init_scale}
    if iterations is not None:
        over.update(iterations=iterations, densify_from=min(100, iterations // 4),
                    densify_until=iterations * 3 // 4, densify_every=50)
    return TrainConfig.preset(preset, **over)


MASK_RULES = ("fused", "fused_cue")


def run_detect(scene: Path, out: Path, preset: str = "cpu", iters: int | None = None, feature: str | None = None,
               colmap: Path | None = None, reference_ply: Path | None = None, train_preset: str | None = None,
               gt_poses: bool = False, refine_steps: int | None = None, train_iters: int | None = None,
               init_scale: float | None = None, cue: dict | None = None, mask_rule: str | None = None) -> dict:
    """The body of `oscd detect` (a plain function the flows can call)."""
    from oscd_core.change import OnlineDetector, SceneLayout, detect_online, frames_from_folder, inference_camera
    from oscd_core.io import load_gt_masks
    from oscd_core.recon.reference import build_reference

    cfg = _config(preset, iters, feature, cue=cue)
    if mask_rule is not None:
        if mask_rule not in MASK_RULES:
            raise InputError(f"--mask-rule {mask_rule!r}: choose one of {', '.join(MASK_RULES)}")
        cfg = cfg.with_fusion(mask_rule=mask_rule)
    layout = SceneLayout.from_dir(scene, colmap, use_gt_poses=gt_poses)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ref, index = build_reference(layout.reference_images, out / "cache", layout.reference_model, sfm=preset,
                                 train=train_config(train_preset or preset, train_iters, init_scale), pose=cfg.pose,
                                 reference_ply=reference_ply)
    setup_s = time.perf_counter() - t0
    intr = inference_camera(layout, ref.cameras)
    det = OnlineDetector(ref, index, cfg)
    (out / "change_mask").mkdir(exist_ok=True)
    (out / "change_mask_refined").mkdir(exist_ok=True)
    results, shapes = [], {}
    t0 = time.perf_counter()
    for r in detect_online(ref, index, frames_from_folder(layout.inference_images, intr), cfg, detector=det):
        results.append(r)
        if r.mask is not None:
            shapes[r.name] = r.mask.shape
            _write_mask(out / "change_mask" / f"{r.name}.png", r.mask, r.mask.shape)
        elif r.status != "ok":
            typer.secho(f"frame {r.name}: {r.status} ({r.reason})", err=True, fg=typer.colors.YELLOW)
    online_s = time.perf_counter() - t0
    if not results:
        raise InputError(f"no images in {layout.inference_images}")
    online = {r.name: r.mask for r in results}
    t0 = time.perf_counter()
    refined = det.refine(refine_steps)
    refine_s = time.perf_counter() - t0
    default_shape = next(iter(shapes.values()), (intr.height, intr.width) if not isinstance(intr, dict) else
                         (next(iter(intr.values())).height, next(iter(intr.values())).width))
    for r in results:   # unlocalised / unreadable frames get an empty mask file, reported in poses.json
        if r.mask is None:
            _write_mask(out / "change_mask" / f"{r.name}.png", None, default_shape)
        _write_mask(out / "change_mask_refined" / f"{r.name}.png", refined.get(r.name), default_shape)
    (out / "poses.json").write_text(json.dumps([r.to_dict() for r in results], indent=1))
    from oscd_core.change.online import MODULES
    from oscd_core.metrics import timing_summary

    ok = [r for r in results if r.ok]
    timing = {"setup_s": setup_s, "online_s": online_s, "refine_s": refine_s, "frames": len(results),
              "localised": len(ok), "fps": len(results) / online_s if online_s else None,
              "breakdown_ms": timing_summary([r.timings_ms for r in ok], MODULES)}
    (out / "timings.json").write_text(json.dumps(timing, indent=1))
    summary = {"timings": timing}
    if layout.gt_masks is not None:
        gt = load_gt_masks(layout.gt_masks)
        summary["evaluation"] = {"online": _scores(online, gt), "refined": _scores(refined, gt)}
        (out / "evaluation.json").write_text(json.dumps(summary["evaluation"], indent=1))
    return summary


# ---------------------------------------------------------------------------------------
# the benchmark
# ---------------------------------------------------------------------------------------
def _time_fusion(state, n_steps: int, backend: str) -> tuple[float, float, float]:
    """(sparse s/step, autograd s/step, max |Δloss|) for the same steps on the same views;
    the autograd path re-rasterises R_change with `backend` at every step."""
    from oscd_core.change import fusion

    rng = np.random.default_rng(0)
    idx = [int(rng.integers(0, len(state.views))) for _ in range(n_steps)]
    res = {}
    for path in ("sparse", "autograd"):
        st = state.fork()
        st.reset()
        t0 = time.perf_counter()
        losses = [fusion.fusion_step(st, i, path, backend) for i in idx]
        res[path] = ((time.perf_counter() - t0) / n_steps, losses)
    dl = float(np.max(np.abs(np.array(res["sparse"][1]) - np.array(res["autograd"][1]))))
    return res["sparse"][0], res["autograd"][0], dl


def bench_scene(scene: Path, cache: Path, preset: str, train_preset: str, refine_steps: int, offline_steps: int,
                speed_steps: int, feature: str | None, train_iters: int | None = None,
                init_scale: float | None = None, cue: dict | None = None) -> dict:
    from oscd_core.change import OnlineDetector, SceneLayout, baselines, frames_from_folder, inference_camera
    from oscd_core.change.fusion import optimise
    from oscd_core.change.online import MODULES, replay_online
    from oscd_core.change.representation import ChangeState
    from oscd_core.io import load_gt_masks
    from oscd_core.metrics import timing_summary
    from oscd_core.recon.reference import build_reference

    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    cfg = _config(preset, 16, feature, keep_cues=True, cue=cue)
    t0 = time.perf_counter()
    ref, index = build_reference(layout.reference_images, cache / scene.name, layout.reference_model, sfm=preset,
                                 train=train_config(train_preset, train_iters, init_scale), pose=cfg.pose)
    setup_s = time.perf_counter() - t0
    gt = load_gt_masks(layout.gt_masks)
    intr = inference_camera(layout, ref.cameras)
    frames = list(frames_from_folder(layout.inference_images, intr))   # read before timing: I/O excluded
    det = OnlineDetector(ref, index, cfg)
    det.localiser  # noqa: B018 - one-time setup outside the timed loop
    if frames and ref.cameras:
        det.warm_up(next(iter(ref.cameras.values())).resized(frames[0].camera.width, frames[0].camera.height))
    t0 = time.perf_counter()
    results = [det.process(f) for f in frames]
    wall = time.perf_counter() - t0
    ok = [r for r in results if r.ok]
    online = {r.name: r.mask for r in results}
    out = {"scene": scene.name, "frames": len(results), "localised": len(ok), "setup_s": setup_s,
           "n_gaussians": len(ref.gaussians), "reference": ref.info, "fps": len(results) / wall,
           "breakdown_ms": timing_summary([r.timings_ms for r in ok], MODULES)}
    out["online"] = _scores(online, gt)
    state0 = det.state.fork()
    t0 = time.perf_counter()
    out["refined"] = _scores(det.refine(refine_steps), gt)
    out["refine_s"] = time.perf_counter() - t0
    # the 'fused_cue' mask rule (a variant): the same fusion runs, masks thresholded with the frame's cue
    variant, _, _ = replay_online(det.gaussians, state0.views, cfg, rule="fused_cue")
    out["variants"] = {"online_fused_cue": _scores(variant, gt),
                       "refined_fused_cue": _scores(det.state.masks("fused_cue"), gt)}
    off = ChangeState.create(det.gaussians, cfg.fusion)
    off.views = list(state0.views)
    t0 = time.perf_counter()
    optimise(off, offline_steps, progress="offline fusion")
    out["offline"] = _scores(off.masks(), gt)
    out["offline_s"] = time.perf_counter() - t0
    cams = {r.name: r.camera for r in ok}
    out["baselines"] = {
        "mv3dcd": _scores(baselines.mv3dcd_masks(det.gaussians, state0.views, det.cues, cfg, images=det.images,
                                                 renders=det.renders), gt),
        "pairwise": _scores(baselines.pairwise_masks(det.cues, cfg.baselines), gt),
        "nearest": _scores(baselines.nearest_masks(det.images, cams, ref.cameras, ref.images, cfg), gt),
    }
    # fusion speed: autograd rasteriser path vs sparse path, the same steps
    if state0.views and speed_steps > 0:
        from oscd_core.render.numba_backend import numba_available

        backend = "numba" if numba_available() else "torch"   # the fastest differentiable CPU rasteriser
        ts, ta, dl = _time_fusion(state0, speed_steps, backend)
        out["fusion_ms_per_step"] = {"sparse": ts * 1e3, "autograd": ta * 1e3, "max_loss_diff": dl,
                                     "autograd_backend": backend}
        out["fusion_speedup"] = ta / ts
    # n_iter sweep: same poses and cues, fusion re-run; FPS = frames / (measured non-fusion time + fusion time)
    non_fusion_s = sum(sum(v for k, v in r.timings_ms.items() if k != "fusion") for r in results) / 1e3
    out["sweep"] = {}
    for n in SWEEP:
        masks, fs, _ = replay_online(det.gaussians, state0.views, cfg, n_iter=n)
        out["sweep"][str(n)] = {"f1": _scores(masks, gt)["f1"], "fps": len(results) / (non_fusion_s + fs)}
    return out


def _mean(scenes: list[dict]) -> dict:
    def m(get):
        vals = [get(s) for s in scenes]
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    out = {k: {"miou": m(lambda s, k=k: s[k]["miou"]), "f1": m(lambda s, k=k: s[k]["f1"])}
           for k in ("online", "refined", "offline")}
    out["baselines"] = {b: {"miou": m(lambda s, b=b: s["baselines"][b]["miou"]),
                            "f1": m(lambda s, b=b: s["baselines"][b]["f1"])} for b in ("mv3dcd", "pairwise", "nearest")}
    out["variants"] = {v: {"miou": m(lambda s, v=v: s.get("variants", {}).get(v, {}).get("miou")),
                           "f1": m(lambda s, v=v: s.get("variants", {}).get(v, {}).get("f1"))}
                       for v in ("online_fused_cue", "refined_fused_cue")}
    out["fps"] = m(lambda s: s["fps"])
    out["fusion_speedup"] = m(lambda s: s.get("fusion_speedup"))
    mods = scenes[0]["breakdown_ms"].keys() if scenes else []
    out["breakdown_ms"] = {k: m(lambda s, k=k: s["breakdown_ms"][k]) for k in mods}
    out["sweep"] = {n: {"f1": m(lambda s, n=n: s["sweep"][n]["f1"]), "fps": m(lambda s, n=n: s["sweep"][n]["fps"])}
                    for n in (scenes[0]["sweep"] if scenes else {})}
    return out


def print_table(scenes: list[dict], mean: dict) -> None:
    cols = ["online", "refined", "offline", "baselines.mv3dcd", "baselines.pairwise", "baselines.nearest"]
    head = f"{'scene':<24}" + "".join(f"{c.split('.')[-1]:>16}" for c in cols) + f"{'fps':>7}"
    typer.echo("mIoU / F1 per method")
    typer.echo(head)
    typer.echo("-" * len(head))

    def get(s, c):
        return s["baselines"][c.split(".")[1]] if c.startswith("baselines.") else s[c]

    for s in scenes:
        typer.echo(f"{s['scene']:<24}" + "".join(f"{get(s, c)['miou']:>8.3f}{get(s, c)['f1']:>8.3f}" for c in cols)
                   + f"{s['fps']:>7.2f}")
    typer.echo(f"{'mean':<24}" + "".join(f"{get(mean, c)['miou']:>8.3f}{get(mean, c)['f1']:>8.3f}" for c in cols)
               + f"{mean['fps']:>7.2f}")
    if mean.get("variants", {}).get("online_fused_cue", {}).get("f1") is not None:
        typer.echo("mask rule 'fused_cue' (variant): " + ", ".join(
            f"{k.split('_')[0]} mIoU {v['miou']:.3f} F1 {v['f1']:.3f}" for k, v in mean["variants"].items()))
    typer.echo("breakdown (ms/frame): " + ", ".join(f"{k} {v:.1f}" for k, v in mean["breakdown_ms"].items()))
    if mean.get("fusion_speedup"):
        typer.echo(f"fusion speedup (autograd / sparse): {mean['fusion_speedup']:.1f}x")
    typer.echo("sweep n_iter: " + ", ".join(f"{n}: F1 {v['f1']:.3f} @ {v['fps']:.2f} fps" for n, v in mean["sweep"].items()))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    @app.command("detect")
    def detect_cmd(
        scene: Path = typer.Argument(..., help="scene folder in the PASLCD-online layout"),
        out: Path = typer.Option(..., "--out", help="output folder (masks, poses, timings, evaluation, cache/)"),
        preset: str = typer.Option("cpu", "--preset", help="cpu or gpu"),
        iters: Optional[int] = typer.Option(None, "--iters", help="fusion steps per frame (default 16)"),
        feature: Optional[str] = typer.Option(None, "--feature", help="feature cue: xfeat (default) or sam2"),
        colmap: Optional[Path] = typer.Option(None, "--colmap", help="COLMAP model of the reference (skips SfM)"),
        reference_ply: Optional[Path] = typer.Option(None, "--reference-ply", help="reference 3DGS PLY (skips training)"),
        gt_poses: bool = typer.Option(False, "--gt-poses", help="use reference_scene/sparse_gt as the reference model"),
        refine_steps: Optional[int] = typer.Option(None, "--refine-steps", help="post-refinement steps (default 3000)"),
        train_preset: Optional[str] = typer.Option(None, "--train-preset", help="3DGS training preset (default: --preset)"),
        train_iters: Optional[int] = typer.Option(None, "--train-iters", help="shorter 3DGS schedule (iterations)"),
        init_scale: Optional[float] = typer.Option(None, "--init-scale", help="initial Gaussian size factor (e.g. 0.5)"),
        cue: Optional[list[str]] = typer.Option(None, "--cue", help="cue setting KEY=VALUE (repeatable), e.g. "
                                                "pixel_cue=l1_dssim, feature_upsample=1"),
        mask_rule: Optional[str] = typer.Option(None, "--mask-rule", help="fused (m > 0.5, default) or fused_cue "
                                                "(the change map averaged with the frame's cue)"),
    ) -> None:
        """Online change detection on one scene; writes masks, poses, timings (and an evaluation)."""
        s = run_detect(scene, out, preset, iters, feature, colmap, reference_ply, train_preset, gt_poses, refine_steps,
                       train_iters, init_scale, parse_cue_options(cue), mask_rule)
        t = s["timings"]
        typer.echo(f"{t['localised']}/{t['frames']} frames localised, {t['fps']:.2f} fps online; masks in {out}")
        for k, v in s.get("evaluation", {}).items():
            typer.echo(f"{k:<8} mIoU {v['miou']:.3f}  F1 {v['f1']:.3f}")

    @bench_app.command("detect")
    def bench_detect(
        json_path: Path = typer.Option(..., "--json", help="where to write the results"),
        suite: str = typer.Option("dev", "--suite", help="synthetic suite ('dev')"),
        scene: Optional[list[Path]] = typer.Option(None, "--scene", help="scene folder(s) instead of the suite"),
        limit: Optional[int] = typer.Option(None, "--limit", help="only the first N scenes of the suite"),
        preset: str = typer.Option("cpu", "--preset"),
        train_preset: Optional[str] = typer.Option(None, "--train-preset", help="3DGS training preset"),
        cache: Path = typer.Option(Path("out/bench_detect_cache"), "--cache", help="per-scene reference cache"),
        refine_steps: int = typer.Option(3000, "--refine-steps"),
        offline_steps: int = typer.Option(3000, "--offline-steps"),
        speed_steps: int = typer.Option(8, "--speed-steps", help="fusion steps timed on both paths"),
        feature: Optional[str] = typer.Option(None, "--feature"),
        train_iters: Optional[int] = typer.Option(None, "--train-iters", help="shorter 3DGS schedule (iterations)"),
        init_scale: Optional[float] = typer.Option(None, "--init-scale", help="initial Gaussian size factor"),
        resume: bool = typer.Option(False, "--resume", help="keep the scenes already in --json, run the others"),
        cue: Optional[list[str]] = typer.Option(None, "--cue", help="cue setting KEY=VALUE (repeatable)"),
    ) -> None:
        """Online / refined / offline / baselines on the dev suite: table + JSON."""
        cue_over = parse_cue_options(cue)
        _config(preset, 16, feature, cue=cue_over)   # a bad --cue fails before any scene runs
        if scene:
            scenes = list(scene)
        elif suite == "dev":
            from oscd_core.synthetic import dev_suite

            scenes = [Path(p) for p in dev_suite()]
        else:
            raise InputError(f"unknown suite {suite!r}; use 'dev' or --scene")
        if limit:
            scenes = scenes[:limit]
        rows = []
        if resume and json_path.is_file():
            done = json.loads(json_path.read_text()).get("scenes", {})
            rows = [done[sc.name] for sc in scenes if sc.name in done]
            scenes = [sc for sc in scenes if sc.name not in done]
        for sc in scenes:
            typer.echo(f"scene {sc.name} ...", err=True)
            rows.append(bench_scene(sc, cache, preset, train_preset or preset, refine_steps, offline_steps,
                                    speed_steps, feature, train_iters, init_scale, cue_over))
            _write_bench(json_path, rows, preset, train_preset, refine_steps, offline_steps, train_iters, init_scale,
                         cue_over)
        if not scenes:
            _write_bench(json_path, rows, preset, train_preset, refine_steps, offline_steps, train_iters, init_scale,
                         cue_over)
        print_table(rows, _mean(rows))


def _write_bench(json_path: Path, rows: list[dict], preset, train_preset, refine_steps, offline_steps, train_iters,
                 init_scale, cue: dict | None = None) -> None:
    mean = _mean(rows)
    settings = {"preset": preset, "train_preset": train_preset or preset, "refine_steps": refine_steps,
                "offline_steps": offline_steps, "train_iters": train_iters, "init_scale": init_scale,
                "cue_overrides": cue or {}, "n_scenes": len(rows)}
    doc = {"scenes": {r["scene"]: r for r in rows}, "mean": mean,
           **{k: mean[k] for k in ("fps", "breakdown_ms", "fusion_speedup", "sweep")}, "settings": settings}
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(doc, indent=1, default=float))
