"""`oscd reconstruct`: the reference stage (SfM or a given COLMAP model, 3DGS training,
pose index; `oscd_core.recon.reference.build_reference`) on a reference capture."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer

from oscd_core.recon.reference import build_reference
from oscd_core.recon.train import TrainConfig


def reconstruct(
    images_dir: Path = typer.Argument(..., help="folder of reference photos"),
    out: Path = typer.Option(..., "--out", help="output folder (point_cloud.ply, summary.json, work/ cache)"),
    preset: str = typer.Option("cpu", help="training preset: cpu, gpu, paper, test (SfM and pose index: gpu when training is on CUDA)"),
    colmap: Optional[Path] = typer.Option(None, "--colmap", help="use this COLMAP model instead of running SfM"),
) -> None:
    """Reconstruct a reference 3DGS scene from photos; writes point_cloud.ply and summary.json."""
    t0 = time.perf_counter()
    stage = "gpu" if TrainConfig.preset(preset).device == "cuda" else "cpu"   # SfM and pose index where training runs
    scene, _ = build_reference(images_dir, out / "work", colmap, sfm=stage, train=preset, pose=stage)
    out.mkdir(parents=True, exist_ok=True)
    scene.gaussians.save_ply(out / "point_cloud.ply")
    summary = {**scene.info, "preset": preset, "seconds": round(time.perf_counter() - t0, 2)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    typer.echo(json.dumps(summary, indent=2))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("reconstruct")(reconstruct)
