"""`oscd detect` and `oscd bench detect` (`oscd_core.eval.detect`; issue 5): parse the
options, print the table, write the JSON.

Settings: `--preset cpu|gpu|paper` (ChangeConfig presets with their values resolved) and
`--set SECTION.KEY=VALUE` (repeatable) for any other setting, e.g. `--set fusion.n_iter=8
--set cues.feature=sam2 --set fusion.mask_rule=fused_cue`; the reference's training
schedule has its own options (`--train-preset`, `--train-iters`, `--init-scale`).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Optional

import typer

from oscd_core.change import ChangeConfig
from oscd_core.config import parse_assignments
from oscd_core.errors import InputError
from oscd_core.eval.detect import bench_document, bench_long, bench_scene, bench_summary, detect_scene, train_config

log = logging.getLogger(__name__)

SET_HELP = "change-detection setting SECTION.KEY=VALUE (repeatable), e.g. cues.pixel_cue=l1_dssim, fusion.n_iter=8"
SUITE_HELP = "synthetic suite: 'dev' (the defaults were chosen on it) or 'test' (held-out seeds of the same kinds)"


def change_config(preset: str, sets: list[str] | None) -> ChangeConfig:
    """The ChangeConfig of `--preset` and `--set` options (validated: one InputError)."""
    return ChangeConfig.preset(preset, parse_assignments(sets))


def suite_scenes(scene: list[Path] | None, suite: str, limit: int | None) -> list[Path]:
    """The scenes of a bench: the `--scene` folders, else the suite's (the first `limit`)."""
    if scene:
        scenes = list(scene)
    else:
        from oscd_core.synthetic import suite_sites

        scenes = [Path(p) for p in suite_sites(suite)]
    return scenes[:limit] if limit else scenes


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
    for k, v in mean.get("variants", {}).items():
        if v.get("f1") is not None:
            stage, rule = k.split("_", 1)
            typer.echo(f"mask rule '{rule}' (variant), {stage}: mIoU {v['miou']:.3f} F1 {v['f1']:.3f}")
    paper = mean.get("paper", {})
    if paper.get("online", {}).get("f1") is not None:
        pf = paper.get("flagged_fraction", {})
        typer.echo(f"paper preset (same poses): online F1 {paper['online']['f1']:.3f}, refined F1 "
                   f"{paper['refined']['f1']:.3f}; pixels flagged {pf.get('online') or 0:.2%} / {pf.get('refined') or 0:.2%}")
    ff = mean.get("flagged_fraction", {})
    if ff.get("online") is not None:
        typer.echo(f"pixels flagged: online {ff['online']:.2%}, refined {ff['refined']:.2%}")
    typer.echo("breakdown (ms/frame): " + ", ".join(f"{k} {v:.1f}" for k, v in mean["breakdown_ms"].items()))
    print_loops(scenes, mean.get("loops", {}))
    if mean.get("fusion_speedup"):
        typer.echo(f"fusion speedup (autograd / sparse): {mean['fusion_speedup']:.1f}x")
    typer.echo("sweep n_iter: " + ", ".join(f"{n}: F1 {v['f1']:.3f} @ {v['fps']:.2f} fps" for n, v in mean["sweep"].items()))


def print_loops(scenes: list[dict], loops: dict) -> None:
    """The two online loops on the same frames: FPS per scene, the medians, the ratio, the
    breakdown and F1 of each."""
    if not loops:
        return
    typer.echo("online loop (wall-clock FPS on the same frames; the pipelined loop's module times overlap)")
    head = f"{'scene':<24}{'sequential':>12}{'pipelined':>12}{'ratio':>8}{'F1 seq':>9}{'F1 pipe':>9}{'same masks':>12}"
    typer.echo(head)
    typer.echo("-" * len(head))
    for s in scenes:
        lp = s.get("loops")
        if lp:
            typer.echo(f"{s['scene']:<24}{lp['sequential']['fps']:>12.2f}{lp['pipelined']['fps']:>12.2f}"
                       f"{lp['speedup']:>8.2f}{lp['sequential']['online']['f1']:>9.3f}"
                       f"{lp['pipelined']['online']['f1']:>9.3f}{'yes' if lp['masks_identical'] else 'NO':>12}")
    sq, pp = loops["sequential"], loops["pipelined"]
    typer.echo(f"{'median':<24}{sq['fps_median']:>12.2f}{pp['fps_median']:>12.2f}{loops['speedup_median']:>8.2f}"
               f"{sq['f1']:>9.3f}{pp['f1']:>9.3f}{'yes' if loops['masks_identical'] else 'NO':>12}")
    ac, la = loops["available_cores"], loops["load_avg_1min"]
    typer.echo(f"cores this process got during the runs: median {ac['median']:.2f} (min {ac['min']:.2f}); load "
               f"average {la['min']:.2f}–{la['max']:.2f}; pipelined bound on 2 free cores (model, from the "
               f"sequential breakdown): {loops['pipelined_bound_fps_2_cores_median']:.2f} fps")
    for name in ("sequential", "pipelined"):
        typer.echo(f"breakdown {name} (ms/frame): "
                   + ", ".join(f"{k} {v:.1f}" for k, v in loops[name]["breakdown_ms"].items())
                   + f"; CPU {loops[name]['cpu_ms_per_frame']:.0f} ms/frame")


def _bench_long(json_path: Path, scenes: list[Path], cache: Path, cfg: ChangeConfig, train, n: int,
                refine_steps: int, window: int, settings: dict) -> None:
    """`oscd bench detect --long N`: one long round per scene, a line each, the JSON."""
    rows = []
    for sc in scenes:
        typer.echo(f"scene {sc.name}: {n}-frame round ...", err=True)
        r = bench_long(sc, cache, cfg, train, n, refine_steps, window)
        rows.append(r)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps({"scenes": {x["scene"]: x for x in rows}, "settings": settings},
                                        indent=1, default=float))
        s, lg = r["short"], r["long"]
        typer.echo(f"{sc.name}: {s['frames']} frames F1 online {s['online']['f1']:.3f} refined "
                   f"{s['refined']['f1']:.3f} | {lg['frames']} frames F1 online {lg['online']['f1']:.3f} refined "
                   f"{lg['refined']['f1']:.3f}; FPS first {lg['fps_first']:.2f} last {lg['fps_last']:.2f} "
                   f"({r['fps_last_over_first']:.2f}x; window means {r['fps_last_over_first_mean']:.2f}x; "
                   f"the windows as rounds of their own {r['fps_view_ratio']:.2f}x, the machine's clock "
                   f"{1 / r['clock_last_over_first']:.2f}x, so the round's length {r['fps_growth']:.2f}x); "
                   f"peak RSS {r['peak_rss_bytes'] / 1e9:.2f} GB; "
                   f"{lg['memory']['bytes_per_view'] / 1e6:.1f} MB per view, "
                   f"{lg['memory']['hot_views']} in RAM, {lg['memory']['spilled_bytes'] / 1e9:.1f} GB spilled")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    @app.command("detect")
    def detect_cmd(
        scene: Path = typer.Argument(..., help="scene folder in the PASLCD-online layout"),
        out: Path = typer.Option(..., "--out", help="output folder (masks, poses, timings, evaluation, cache/)"),
        preset: str = typer.Option("cpu", "--preset", help="change-detection preset: cpu, gpu or paper"),
        sets: Optional[list[str]] = typer.Option(None, "--set", help=SET_HELP),
        colmap: Optional[Path] = typer.Option(None, "--colmap", help="COLMAP model of the reference (skips SfM)"),
        reference_ply: Optional[Path] = typer.Option(None, "--reference-ply", help="reference 3DGS PLY (skips training)"),
        gt_poses: bool = typer.Option(False, "--gt-poses", help="use reference_scene/sparse_gt as the reference model"),
        refine_steps: Optional[int] = typer.Option(None, "--refine-steps", help="post-refinement steps (default: the "
                                                   "preset's budget per view)"),
        train_preset: Optional[str] = typer.Option(None, "--train-preset", help="3DGS training preset (default: cpu, "
                                                   "gpu for --preset gpu)"),
        train_iters: Optional[int] = typer.Option(None, "--train-iters", help="shorter 3DGS schedule (iterations)"),
        init_scale: Optional[float] = typer.Option(None, "--init-scale", help="initial Gaussian size factor (e.g. 0.5)"),
    ) -> None:
        """Online change detection on one scene; writes masks, poses, timings (and an evaluation)."""
        cfg = change_config(preset, sets)
        train = train_config(train_preset or ("gpu" if preset == "gpu" else "cpu"), train_iters, init_scale)

        def skipped(r) -> None:
            typer.secho(f"frame {r.name}: {r.status} ({r.reason})", err=True, fg=typer.colors.YELLOW)

        s = detect_scene(scene, out, cfg, train, colmap, reference_ply, gt_poses, refine_steps, on_skipped=skipped)
        t = s["timings"]
        typer.echo(f"{t['localised']}/{t['frames']} frames localised, {t['fps']:.2f} fps online; masks in {out}")
        for k, v in s.get("evaluation", {}).items():
            typer.echo(f"{k:<8} mIoU {v['miou']:.3f}  F1 {v['f1']:.3f}")

    @bench_app.command("detect")
    def bench_detect(
        json_path: Path = typer.Option(..., "--json", help="where to write the results"),
        suite: str = typer.Option("dev", "--suite", help=SUITE_HELP),
        scene: Optional[list[Path]] = typer.Option(None, "--scene", help="scene folder(s) instead of the suite"),
        limit: Optional[int] = typer.Option(None, "--limit", help="only the first N scenes of the suite"),
        preset: str = typer.Option("cpu", "--preset", help="change-detection preset: cpu, gpu or paper"),
        sets: Optional[list[str]] = typer.Option(None, "--set", help=SET_HELP),
        train_preset: Optional[str] = typer.Option(None, "--train-preset", help="3DGS training preset"),
        cache: Path = typer.Option(Path("out/bench_detect_cache"), "--cache", help="per-scene reference cache"),
        refine_steps: Optional[int] = typer.Option(None, "--refine-steps", help="post-refinement steps (default: "
                                                   "the preset's budget per view)"),
        offline_steps: Optional[int] = typer.Option(None, "--offline-steps", help="offline mode's steps (default: "
                                                    "the preset's)"),
        speed_steps: int = typer.Option(8, "--speed-steps", help="fusion steps timed on both paths"),
        train_iters: Optional[int] = typer.Option(None, "--train-iters", help="shorter 3DGS schedule (iterations)"),
        init_scale: Optional[float] = typer.Option(None, "--init-scale", help="initial Gaussian size factor"),
        resume: bool = typer.Option(False, "--resume", help="keep the scenes already in --json, run the others"),
        long: Optional[int] = typer.Option(None, "--long", help="instead: a round of N frames along each scene's "
                                           "path (generated, cached under --cache/long), peak RSS, FPS of the "
                                           "first/last 100 frames and F1 vs the scene's 25-frame round"),
        window: int = typer.Option(100, "--window", help="--long: frames of the first/last FPS windows"),
        loop_repeats: int = typer.Option(1, "--loop-repeats", help="runs of each online loop (sequential and "
                                         "pipelined, alternately) per scene; the median FPS is reported"),
    ) -> None:
        """Online / refined / offline / baselines on the dev suite: table + JSON."""
        cfg = change_config(preset, sets)   # a bad --set fails before any scene runs
        tpreset = train_preset or ("gpu" if preset == "gpu" else "cpu")
        train = train_config(tpreset, train_iters, init_scale)
        scenes = suite_scenes(scene, suite, limit)
        if long:
            _bench_long(json_path, scenes, cache, cfg, train, long, refine_steps, window,
                        {"preset": preset, "train_preset": tpreset, "refine_steps": refine_steps, "long": long,
                         "window": window,
                         "overrides": parse_assignments(sets), "change_config": cfg.model_dump(mode="json")})
            return
        rows = []
        if resume and json_path.is_file():
            done = json.loads(json_path.read_text()).get("scenes", {})
            rows = [done[sc.name] for sc in scenes if sc.name in done]
            scenes = [sc for sc in scenes if sc.name not in done]
        settings = {"preset": preset, "train_preset": tpreset, "refine_steps": refine_steps,
                    "offline_steps": offline_steps, "train_iters": train_iters, "init_scale": init_scale,
                    "loop_repeats": loop_repeats,
                    "overrides": parse_assignments(sets), "change_config": cfg.model_dump(mode="json")}

        def write() -> None:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(json.dumps(bench_document(rows, settings), indent=1, default=float))

        for sc in scenes:
            typer.echo(f"scene {sc.name} ...", err=True)
            rows.append(bench_scene(sc, cache, cfg, train, refine_steps, offline_steps, speed_steps, loop_repeats))
            write()
        if not scenes:
            write()
        print_table(rows, bench_summary(rows))
