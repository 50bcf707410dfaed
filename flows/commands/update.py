"""`oscd bench update` (`oscd_core.eval.update`; issue 11): parse the options, print the
table, write the JSON.

The reference of each scene comes from `--reference-cache DIR/<scene>/reference.ply`
(default: `--cache`; the detect bench's cache, where `oscd bench detect --cache DIR`
trains it once), read only; a scene without one gets it trained into `--cache` first.
Method (b)'s from-scratch 3DGS is kept in `--cache DIR/<scene>/` by its settings' hash. `--set KEY=VALUE` (repeatable) overrides our update preset
(e.g. `--set global_iterations=200 --set replay_weight=1.0`). `--variant KEY=VALUE` (repeatable)
adds a fifth method, "variant": our update with those overrides on top of `--set`, run in the
same process on the same data, so a candidate default is compared with the default side by side.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Optional

import typer

from flows.commands.detect import SUITE_HELP, suite_scenes
from oscd_core.config import apply_overrides, parse_assignments
from oscd_core.errors import InputError

log = logging.getLogger(__name__)

COLS = ("psnr", "ssim", "lpips", "psnr_changed", "psnr_unchanged", "gaussians", "seconds")


def _fmt(v, key: str) -> str:
    if v is None:
        return f"{'-':>10}"
    if key == "gaussians":
        return f"{int(v):>10d}"
    if key in ("ssim", "lpips"):
        return f"{v:>10.4f}"
    return f"{v:>10.2f}"


def print_table(doc: dict) -> None:
    """Per scene and mean: one row per method, plus the fading check."""
    from oscd_core.eval.update import METHODS

    head = f"{'scene':<24}{'method':<11}" + "".join(f"{c:>10}" for c in ("psnr", "ssim", "lpips", "psnr_in",
                                                                       "psnr_out", "gaussians", "seconds"))
    head += f"{'fading dB':>10}{'(all)':>8}"
    typer.echo(head)
    typer.echo("-" * len(head))
    for name, s in [*doc["scenes"].items(), ("mean", doc["mean"])]:
        for m in METHODS:
            if m not in s:
                continue
            fading, every = (s.get(k, {}).get(m) for k in ("fading_db", "fading_db_all_unseen"))
            typer.echo(f"{name:<24}{m:<11}" + "".join(_fmt(s[m].get(k), k) for k in COLS)
                       + (f"{fading:>10.3f}" if fading is not None else f"{'-':>10}")
                       + (f"{every:>8.3f}" if every is not None else f"{'-':>8}"))
    t_keys = ("psnr_over_scratch", "psnr_over_paper", "lpips_over_scratch", "psnr_changed_over_scratch",
              "time_ratio", "fading_db")
    typer.echo("\ntargets: (d) − (b) PSNR ≥ 1.0, (d) − (c) ≥ 0.3, (d) − (b) LPIPS ≤ 0, (d) − (b) inside the "
               "masks ≥ −1.0, (b) s / (d) s ≥ 8, fading ≤ 0.1 dB")
    typer.echo(f"{'scene':<24}" + "".join(f"{k.replace('_over_', '−'):>22}" for k in t_keys))
    for name, s in [*doc["scenes"].items(), ("mean", doc["mean"])]:
        for key, label in (("targets", name), ("targets_variant", f"{name} (variant)")):
            t = s.get(key)
            if t is not None:
                typer.echo(f"{label:<24}" + "".join(f"{'-':>22}" if t.get(k) is None else f"{t[k]:>22.3f}"
                                                    for k in t_keys))


def _reference(scene: Path, cache: Path, reference_cache: Path):
    from oscd_core.change import SceneLayout
    from oscd_core.gaussians import Gaussians
    from oscd_core.recon.reference import build_reference

    for ply in (reference_cache / scene.name / "reference.ply", cache / scene.name / "reference.ply"):
        if ply.is_file():
            log.info("bench update: reference of %s from %s", scene.name, ply)
            return Gaussians.load_ply(ply)
    layout = SceneLayout.from_dir(scene)
    ref, _ = build_reference(layout.reference_images, cache / scene.name, layout.reference_model)
    return ref.gaussians


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    register_campaign(bench_app)

    @bench_app.command("update")
    def bench_update(
        json_path: Path = typer.Option(..., "--json", help="where to write the results"),
        suite: str = typer.Option("dev", "--suite", help=SUITE_HELP),
        scene: Optional[list[Path]] = typer.Option(None, "--scene", help="scene folder(s) instead of the suite"),
        limit: Optional[int] = typer.Option(None, "--limit", help="only the first N scenes of the suite"),
        cache: Path = typer.Option(Path("out/bench_detect_cache"), "--cache",
                                   help="per-scene cache: the from-scratch runs (and references trained here)"),
        reference_cache: Optional[Path] = typer.Option(None, "--reference-cache",
                                                       help="read-only per-scene references (DIR/<scene>/reference.ply, "
                                                            "e.g. the detect bench's cache); default: --cache"),
        threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads (default: torch's)"),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bars of the training runs"),
        preset: str = typer.Option("cpu", "--preset", help="our update's preset: cpu or gpu"),
        train_preset: str = typer.Option("cpu", "--train-preset", help="3DGS preset of the from-scratch baseline"),
        sets: Optional[list[str]] = typer.Option(None, "--set", help="our update's setting KEY=VALUE (repeatable)"),
        no_lpips: bool = typer.Option(False, "--no-lpips", help="skip LPIPS (VGG on CPU is slow)"),
        variant: Optional[list[str]] = typer.Option(None, "--variant",
                                                    help="also run our update with KEY=VALUE on top of --set "
                                                         "(repeatable): method 'variant'"),
    ) -> None:
        """Reference / from scratch / paper rules / ours on held-out frames: table + JSON."""
        from oscd_core.eval.update import benchmark_update_scene, mean_update_scores
        from oscd_core.update import UpdateConfig

        import torch

        if threads:
            torch.set_num_threads(threads)
        overrides, variant_overrides = parse_assignments(sets), parse_assignments(variant, "--variant")
        ours = apply_overrides(UpdateConfig.preset(preset), overrides)   # fails before any scene
        methods = {"paper": "paper", "ours": ours}
        if variant_overrides:
            methods["variant"] = apply_overrides(ours, variant_overrides)
        scenes = suite_scenes(scene, suite, limit)
        rows: dict[str, dict] = {}
        settings = {"preset": preset, "train_preset": train_preset, "overrides": overrides,
                    "variant": variant_overrides, "lpips": not no_lpips}

        def write() -> None:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            doc = {"scenes": rows, "mean": mean_update_scores(rows), "settings": settings}
            json_path.write_text(json.dumps(doc, indent=1, default=float))

        for sc in scenes:
            typer.echo(f"scene {sc.name} ...", err=True)
            ref = _reference(sc, cache, reference_cache or cache)
            rows[sc.name] = benchmark_update_scene(sc, ref, train_preset, methods,
                                                   with_lpips=not no_lpips, cache_dir=cache / sc.name,
                                                   progress=progress)
            write()
        if not scenes:
            write()
        print_table({"scenes": rows, "mean": mean_update_scores(rows)})


def _survey_template(site_dir: Path, base: Path, site_id: str, train) -> Path:
    """The site's reference survey in `base/surveyed` (once), copied per campaign."""
    from flows import campaign

    store = base / "surveyed"
    if not (store / site_id).exists():
        ref = site_dir / "reference_scene"
        campaign.reference_survey(site_id, str(ref / "images"), str(store), colmap=str(ref / "sparse_gt"),
                                  train=train)
    return store


def register_campaign(bench_app: typer.Typer) -> None:
    @bench_app.command("campaign")
    def bench_campaign(
        json_path: Path = typer.Option(..., "--json", help="where to write the results"),
        preset: str = typer.Option("tiny", "--preset", help="synthetic preset of the site (oscd synth --preset)"),
        seed: int = typer.Option(0, "--seed"),
        rounds: int = typer.Option(3, "--rounds", min=2, help="inspection rounds of the site"),
        out: Path = typer.Option(Path("out/bench_campaign"), "--out", help="folder of the site and the stores"),
        demo_preset: str = typer.Option("demo", "--settings", help="training / detection settings of a demo preset "
                                                                     "(flows.demo.DEMO_PRESETS): demo, tiny or dev"),
        update_preset: str = typer.Option("cpu", "--update-preset", help="scene update preset"),
        mode: str = typer.Option("both", "--mode", help="both | update | no-update | resurvey | all: which "
                                 "campaigns to run; resurvey: each round k ≥ 2 against the survey retaken on the state "
                                 "round k−1 left, the ceiling of what an update can give (all: the three)"),
        sets: Optional[list[str]] = typer.Option(None, "--set", help="the update's setting KEY=VALUE (repeatable), "
                                                                     "e.g. --set global_iterations=450"),
        detect_sets: Optional[list[str]] = typer.Option(None, "--detect-set", help="a detection setting "
                                                        "SECTION.KEY=VALUE over the --settings' preset (repeatable), "
                                                        "e.g. --detect-set fusion.value_sh_degree=0"),
    ) -> None:
        """A multi-round campaign with and without the scene update (and against resurveys, the update's
        ceiling): per round F1 and stale-change rate."""
        import shutil

        from flows.commands.campaign import prefect_env
        from flows.demo import DEMO_PRESETS, run_rounds
        from oscd_core.synthetic import cached_site
        from oscd_core.update import UpdateConfig
        from tasks.settings import change_config

        overrides = parse_assignments(sets)
        apply_overrides(UpdateConfig.preset(update_preset), overrides)          # fails before any training
        update_spec = {"preset": update_preset, **overrides} if overrides else update_preset

        campaigns = {"update": True, "no_update": False, "resurvey": False}
        modes = {"both": ("update", "no_update"), "update": ("update",), "no-update": ("no_update",),
                 "resurvey": ("resurvey",), "all": ("update", "no_update", "resurvey")}
        if mode not in modes:
            raise InputError(f"unknown --mode {mode!r}; choose one of {sorted(modes)}")
        if demo_preset not in DEMO_PRESETS:
            raise InputError(f"unknown settings {demo_preset!r}; choose one of {sorted(DEMO_PRESETS)}")
        p = DEMO_PRESETS[demo_preset]
        detect_overrides = parse_assignments(detect_sets, "--detect-set")
        change = p["change"]
        if detect_overrides:
            change = {**({"preset": change} if isinstance(change, str) else change), **detect_overrides}
            change_config(change)                                              # fails before any training
        out = out.resolve()
        site_id = "bench-site"
        prefect_env(str(out / "surveyed"))
        site_dir = cached_site(preset, seed, rounds=rounds, cache_dir=out / "site",
                               resurvey="resurvey" in modes[mode])
        template = _survey_template(site_dir, out, site_id, p["train"])
        doc: dict = {"site": str(site_dir), "preset": preset, "seed": seed, "rounds": rounds,
                     "settings": demo_preset, "update_preset": update_preset, "update_overrides": overrides,
                     "detect_overrides": detect_overrides, "campaigns": {}}
        for name in modes[mode]:
            store = out / name
            if store.exists():
                shutil.rmtree(store)
            shutil.copytree(template, store, ignore=shutil.ignore_patterns(".locks", ".prefect"))
            typer.echo(f"campaign {name} ...", err=True)
            doc["campaigns"][name] = run_rounds(site_dir, store, site_id, change, p["refine_steps"],
                                                update=campaigns[name], update_preset=update_spec,
                                                echo=lambda m: typer.echo(m, err=True),
                                                resurvey_train=p["train"] if name == "resurvey" else None)
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(json.dumps(doc, indent=1, default=float))
        typer.echo(f"{'campaign':<10}{'round':>6}{'F1':>8}{'prec':>7}{'recall':>7}{'stale %':>9}{'far %':>7}"
                   f"{'FP on added %':>15}{'upd PSNR':>10}{'upd s':>8}{'+MiB':>8}")
        fmt = lambda v, spec: "-" if v is None else f"{v:{spec}}"  # noqa: E731
        for name, rows in doc["campaigns"].items():
            for r in rows:
                e = r.get("errors") or {}
                added = "-" if e.get("fp_added") is None else f"{100 * e['fp_added']:.2f}"
                typer.echo(f"{name:<10}{r['round']:>6}{fmt(r['f1'], '.3f'):>8}{fmt(e.get('precision'), '.3f'):>7}"
                           f"{fmt(e.get('recall'), '.3f'):>7}{100 * r['stale_rate']:>9.2f}"
                           f"{100 * r['stale_far_rate']:>7.2f}{added:>15}"
                           f"{fmt(r['update_psnr'], '.2f'):>10}{fmt(r['update_s'], '.0f'):>8}{r['store_growth_mib']:>8.2f}")
