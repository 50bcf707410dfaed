"""`oscd reconstruct`: SfM (or a given COLMAP model) + 3DGS training of a reference capture."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Optional

import typer

log = logging.getLogger(__name__)


def reconstruct(
    images_dir: Path = typer.Argument(..., help="folder of reference photos"),
    out: Path = typer.Option(..., "--out", help="output folder (point_cloud.ply, summary.json)"),
    preset: str = typer.Option("cpu", help="training preset: cpu, gpu, paper, test"),
    colmap: Optional[Path] = typer.Option(None, "--colmap", help="use this COLMAP model instead of running SfM"),
) -> None:
    """Reconstruct a reference 3DGS scene from photos; writes point_cloud.ply and summary.json."""
    from oscd_core.recon.reference import reconstruct_reference

    t0 = time.perf_counter()
    scene = reconstruct_reference(images_dir, out / "work", preset, colmap)
    out.mkdir(parents=True, exist_ok=True)
    scene.gaussians.save_ply(out / "point_cloud.ply")
    summary = {**scene.summary, "seconds": round(time.perf_counter() - t0, 2)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    typer.echo(json.dumps(summary, indent=2))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("reconstruct")(reconstruct)
