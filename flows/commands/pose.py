"""`oscd bench pose`: the localisation benchmark (`oscd_core.eval.pose`; METHOD.md §2,
issue 4): parses the options, prints the table, writes the JSON."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Optional

import typer

from oscd_core.errors import InputError
from oscd_core.eval.pose import bench_dataset, lund_door_dataset, scene_dataset, suite_datasets


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def print_table(rows: list[dict]) -> None:
    head = f"{'dataset':<22}{'method':<20}{'loc':>7}{'rot° med':>10}{'trans/ext':>11}{'ms/frame':>10}  breakdown (ms)"
    typer.echo(head)
    typer.echo("-" * len(head))
    for r in rows:
        bd = " ".join(f"{k}={_fmt(v, '.1f')}" for k, v in r["ms_breakdown"].items())
        typer.echo(f"{r['name']:<22}{r['method']:<20}{r['localised']:>3}/{r['frames']:<3}"
                   f"{_fmt(r['rot_err_deg_median'], '.3f'):>10}{_fmt(r['trans_err_rel_median'], '.2e'):>11}"
                   f"{_fmt(r['ms_per_frame_median'], '.1f'):>10}  {bd}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    @bench_app.command("pose")
    def bench_pose(
        json_path: Path = typer.Option(..., "--json", help="where to write {'datasets': [...]}"),
        suite: Optional[str] = typer.Option(None, "--suite", help="synthetic suite to run: 'dev', or 'test' "
                                             "(held-out seeds)"),
        real: Optional[Path] = typer.Option(None, "--real", help="lund_door folder (real photos + GT)"),
        scene: Optional[list[Path]] = typer.Option(None, "--scene",
                                                   help="extra PASLCD-layout scene with sparse_gt/ (repeatable)"),
        preset: str = typer.Option("cpu", "--preset", help="pose/SfM preset: cpu or gpu"),
        workdir: Optional[Path] = typer.Option(None, "--workdir", help="keep intermediate files here"),
        cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="synthetic suite cache"),
        anchor: bool = typer.Option(True, "--anchor/--no-anchor", help="also run the pycolmap anchor"),
        threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads (default: torch's)"),
    ) -> None:
        """Localisation accuracy and speed per dataset, with pycolmap registration as the anchor."""
        import torch

        if threads:
            torch.set_num_threads(threads)
        if suite is None and real is None and not scene:
            raise InputError("nothing to run: give --suite dev, --real DIR and/or --scene DIR")
        if suite is not None:
            from oscd_core.synthetic import check_suite

            check_suite(suite)
        tmp = None
        if workdir is None:
            tmp = tempfile.TemporaryDirectory(prefix="oscd-bench-pose-")
            workdir = Path(tmp.name)
        workdir.mkdir(parents=True, exist_ok=True)
        rows: list[dict] = []
        try:
            if real is not None:
                ds = lund_door_dataset(real, workdir / real.name / "data")
                rows += bench_dataset(ds, workdir / real.name, preset, anchor)
            for sc in scene or []:
                ds = scene_dataset(sc, workdir / sc.name)
                rows += bench_dataset(ds, workdir / ds.name, preset, anchor)
            if suite is not None:
                for ds in suite_datasets(suite, cache_dir, workdir):
                    rows += bench_dataset(ds, workdir / ds.name, preset, anchor)
        finally:
            if tmp is not None:
                tmp.cleanup()
        print_table(rows)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps({"datasets": rows, "preset": preset,
                                         "torch_threads": torch.get_num_threads()}, indent=2))
        typer.echo(f"wrote {json_path}")
