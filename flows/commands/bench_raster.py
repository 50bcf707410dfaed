"""`oscd bench raster`: the torch (packed pairs) rasteriser against the tiles baseline.

One row per (backend, width, height, n_gaussians): medians of ≥ 5 timed passes after a
warm-up (each pass times its forward and its forward + backward), each row in a fresh
process so that its peak RSS is its own. `--device cuda` compares `torch` and `gsplat`
on a GPU. Prints a table and writes JSON {"rows": [...]}.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import statistics
import time
from pathlib import Path

import typer

log = logging.getLogger(__name__)

SIZES = [(256, 144), (504, 280)]
COUNTS = [20_000, 50_000, 100_000]


def bench_scene(n: int, seed: int = 0):
    """A room-like volume of N anisotropic Gaussians in front of the camera."""
    import torch
    from dataclasses import replace
    from oscd_core.gaussians import Gaussians

    gen = torch.Generator().manual_seed(seed)
    box = torch.tensor([4.0, 2.5, 3.0])
    pts = (torch.rand(n, 3, generator=gen) - 0.5) * box + torch.tensor([0.0, 0.0, 4.0])
    g = Gaussians.from_points(pts, torch.rand(n, 3, generator=gen), sh_degree=3)
    spacing = float(box.prod() / n) ** (1 / 3)
    return replace(g, log_scales=torch.log(torch.rand(n, 3, generator=gen) * spacing * 0.6 + spacing * 0.1),
                   quats=torch.randn(n, 4, generator=gen),
                   opacity_logits=torch.randn(n, generator=gen) * 1.5,
                   sh=torch.randn(g.sh.shape, generator=gen) * 0.2)


def _row(args: tuple) -> dict:
    backend, width, height, n, repeats, device, allocator, threads = args
    import resource

    import torch
    from oscd_core.camera import Camera
    from oscd_core.render import rasterize
    from oscd_core.runtime import tune_allocator

    if allocator == "tuned":
        tune_allocator()
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    g = bench_scene(n).to(device)
    for t in (g.means, g.log_scales, g.quats, g.opacity_logits, g.sh):
        t.requires_grad_(True)
    cam = Camera(0.8 * width, 0.8 * width, width / 2, height / 2, width, height)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def step() -> tuple[float, float, int]:
        """One training-like pass: forward (autograd on), then backward; both timed."""
        sync()
        t0 = time.perf_counter()
        out = rasterize(g, cam, backend=backend)
        sync()
        t1 = time.perf_counter()
        (out.color.sum() + out.depth.sum()).backward()
        sync()
        return t1 - t0, time.perf_counter() - t0, out.n_pairs

    step()  # warm-up
    runs = [step() for _ in range(repeats)]
    fwd, fb, pairs = [r[0] for r in runs], [r[1] for r in runs], runs[-1][2]
    if backend == "gsplat":  # gsplat does not report pairs; count them with the torch backend
        with torch.no_grad():
            pairs = rasterize(g.detach(), cam, backend="torch").n_pairs
    peak = (torch.cuda.max_memory_allocated() / 2 ** 20 if device == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    fb_ms = statistics.median(fb) * 1e3
    return {"backend": backend, "width": width, "height": height, "n_gaussians": n, "pairs": int(pairs),
            "forward_ms": round(statistics.median(fwd) * 1e3, 1), "forward_backward_ms": round(fb_ms, 1),
            "ns_per_pair": round(fb_ms * 1e6 / max(pairs, 1), 1), "peak_rss_mb": round(peak, 1),
            "device": device, "allocator": allocator, "repeats": repeats, "threads": torch.get_num_threads()}


def run_rows(backends, sizes, counts, repeats, device, allocator, threads=0) -> list[dict]:
    ctx = mp.get_context("spawn")
    jobs = [(b, w, h, n, repeats, device, allocator, threads) for n in counts for (w, h) in sizes for b in backends]
    rows = []
    from tqdm.auto import tqdm

    for job in tqdm(jobs, desc="bench raster", unit="row"):
        with ctx.Pool(1) as pool:  # a fresh process per row: its own peak RSS
            rows.append(pool.apply(_row, (job,)))
    return rows


def print_table(rows: list[dict]) -> None:
    head = f"{'backend':8} {'alloc':6} {'size':>8} {'N':>7} {'pairs':>9} {'fwd ms':>8} {'fwd+bwd ms':>10} {'ns/pair':>8} {'RSS MB':>7}"
    typer.echo(head)
    typer.echo("-" * len(head))
    for r in rows:
        typer.echo(f"{r['backend']:8} {r['allocator']:6} {r['width']:>4}x{r['height']:<3} {r['n_gaussians']:>7} "
                   f"{r['pairs']:>9} {r['forward_ms']:>8.1f} {r['forward_backward_ms']:>10.1f} "
                   f"{r['ns_per_pair']:>8.1f} {r['peak_rss_mb']:>7.0f}")


def speedups(rows: list[dict], base: str, fast: str) -> list[dict]:
    out = []
    for r in rows:
        if r["backend"] != fast:
            continue
        for b in rows:
            if (b["backend"] == base and b["allocator"] == r["allocator"]
                    and (b["width"], b["height"], b["n_gaussians"]) == (r["width"], r["height"], r["n_gaussians"])):
                out.append({"width": r["width"], "height": r["height"], "n_gaussians": r["n_gaussians"],
                            "allocator": r["allocator"],
                            f"{fast}_vs_{base}_forward_backward": round(b["forward_backward_ms"] / r["forward_backward_ms"], 2),
                            f"{fast}_vs_{base}_forward": round(b["forward_ms"] / r["forward_ms"], 2)})
    return out


def bench_raster(
    json_path: Path = typer.Option(..., "--json", help="write the rows here"),
    device: str = typer.Option("cpu", help="cpu (torch vs tiles) or cuda (torch vs gsplat)"),
    repeats: int = typer.Option(5, min=5, help="timed runs per row (median reported)"),
    counts: str = typer.Option(",".join(map(str, COUNTS)), help="comma-separated Gaussian counts"),
    sizes: str = typer.Option(",".join(f"{w}x{h}" for w, h in SIZES), help="comma-separated WxH"),
    allocator: str = typer.Option("tuned", help="tuned (mallopt, what the CLI uses), glibc (defaults) or both"),
    threads: int = typer.Option(0, help="torch CPU threads per row (0: torch's default)"),
) -> None:
    """Rasteriser speed: packed pairs vs 16×16 tiles and vs the compiled numba tiles (CPU), or vs gsplat (CUDA)."""
    from oscd_core.errors import InputError

    if device not in ("cpu", "cuda"):
        raise InputError(f"--device must be cpu or cuda, not {device!r}")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise InputError("--device cuda: no CUDA device is visible on this machine")
    backends = ["torch", "gsplat"] if device == "cuda" else ["torch", "numba", "tiles"]
    try:
        n_list = [int(x) for x in counts.split(",") if x]
        size_list = [tuple(int(v) for v in s.lower().split("x")) for s in sizes.split(",") if s]
    except ValueError:
        raise InputError("--counts takes integers and --sizes WxH pairs, comma-separated") from None
    allocs = ["glibc", "tuned"] if allocator == "both" else [allocator]
    rows = []
    for alloc in allocs:
        rows += run_rows(backends, size_list, n_list, repeats, device, alloc, threads)
    print_table(rows)
    if device == "cpu":   # packed pairs vs the tiles baseline, and the compiled tiles vs packed pairs
        sp = speedups(rows, "tiles", "torch") + speedups(rows, "torch", "numba")
    else:
        sp = speedups(rows, "torch", "gsplat")
    result = {"rows": rows, "speedups": sp, "cpu_count": os.cpu_count()}
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(result, indent=2))
    for s in result["speedups"]:
        typer.echo(json.dumps(s))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    bench_app.command("raster")(bench_raster)
