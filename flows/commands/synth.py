"""`oscd synth`: generate a synthetic inspection site with exact ground truth (issue 3), or
inject changes into a real capture (`--inject REAL_DIR`, issue 12).

Thin CLI over `oscd_core.synthetic.generate_site` and `oscd_core.synthetic.inject_site`;
`--suite dev` fills the cache with the six scenes of the `dev` benchmark suite instead (`--suite test`:
six held-out scenes of the same kinds).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import typer

log = logging.getLogger(__name__)


def synth(
    preset: str = typer.Option("tiny", "--preset", "-p", help="preset name, e.g. tiny, bench, bench_outdoor_360"),
    seed: int = typer.Option(0, "--seed", "-s", help="random seed: same preset + seed → identical files"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="output folder (replaced if an earlier site)"),
    rounds: int = typer.Option(1, "--rounds", "-r", help="successive inspection rounds"),
    preview: bool = typer.Option(False, "--preview", help="also write <out>/preview.png (contact sheet)"),
    resurvey: bool = typer.Option(False, "--resurvey", help="with --rounds ≥ 2: also retake the survey before each "
                                  "round k ≥ 2 on the state round k−1 left (round_NNN/reference_scene/), the "
                                  "ceiling of what a scene update can give that round"),
    suite: Optional[str] = typer.Option(None, "--suite", help="generate/cache a named suite instead: dev, or "
                                         "test (held-out seeds)"),
    list_presets: bool = typer.Option(False, "--list", help="list the presets and exit"),
    inject: Optional[Path] = typer.Option(None, "--inject", help="real capture (images/ + COLMAP model) to inject "
                                          "3D-consistent changes into instead of a synthetic site"),
    changes: int = typer.Option(3, "--changes", help="--inject: changes (added, removed, repainted in turn); "
                                "0 = a no-change site"),
    max_side: int = typer.Option(480, "--max-side", help="--inject: working size, longer image side in px"),
    n_reference: Optional[int] = typer.Option(None, "--n-reference", help="--inject: reference views "
                                              "(default 2/3; the others, interleaved, are inference)"),
    jitter: float = typer.Option(0.0, "--jitter", help="--inject: global photometric jitter of the inference "
                                 "images (e.g. 0.1)"),
    colmap: Optional[Path] = typer.Option(None, "--colmap", help="--inject: COLMAP model folder (default: found "
                                          "in REAL_DIR)"),
    sfm: bool = typer.Option(False, "--sfm", help="--inject: run SfM when REAL_DIR has no COLMAP model"),
    cache: Optional[Path] = typer.Option(None, "--cache", help="--inject: cache of undistorted images and depth "
                                         "(default $OSCD_CACHE/inject)"),
    depth_iters: int = typer.Option(300, "--depth-iters", help="--inject: iterations of the quick depth 3DGS"),
) -> None:
    """Generate a synthetic site: reference + inference captures, GT poses, depth, change masks."""
    from oscd_core.errors import InputError
    from oscd_core.synthetic import PRESETS, generate_site, preset_names, suite_sites

    if list_presets:
        for name in preset_names():
            c = PRESETS.get(name)
            desc = (f"{c.capture.width}x{c.capture.height}, {c.capture.n_reference}+{c.capture.n_inference} views"
                    if c else "alias")
            typer.echo(f"{name:20s} {desc}")
        return
    if suite is not None:
        for path in suite_sites(suite):
            typer.echo(str(path))
        return
    if out is None:
        raise InputError("--out is required: the folder to write the site into")
    if inject is not None:
        from oscd_core.synthetic import InjectConfig, inject_site

        if changes < 0:
            raise InputError(f"--changes {changes}: must be 0 or more")
        cfg = InjectConfig(max_side=max_side, n_reference=n_reference, n_changes=changes, jitter=jitter,
                           depth_iterations=depth_iters)
        path = inject_site(inject, seed, out, cfg, preview=preview, cache=cache, colmap=colmap, sfm=sfm)
        typer.echo(str(path))
        if preview:
            typer.echo(str(path / "preview.png"))
        return
    if resurvey and rounds < 2:
        raise InputError("--resurvey needs --rounds 2 or more: round 1 is compared against the survey itself")
    path = generate_site(preset, seed, out, rounds=rounds, preview=preview, resurvey=resurvey)
    typer.echo(str(path))
    if preview:
        typer.echo(str(path / "preview.png"))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("synth")(synth)
