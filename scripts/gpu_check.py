"""One-shot GPU check for a maintainer with a CUDA GPU (`make gpu-check`; issue 14).

1. gsplat vs torch rasteriser: forward colour and backward gradients on the same scene;
2. `oscd bench raster --device cuda` (torch vs gsplat speed);
3. the online loop (`gpu` change preset) on one dev-suite scene rendered at 1008×560:
   FPS and the per-module breakdown;
4. the `gpu` training preset (gsplat) for a few hundred iterations on that scene.
Prints one table (and writes it as JSON to --json); meant to finish in under 10 minutes.
Without CUDA it prints one line and exits with status 1.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

log = logging.getLogger("gpu_check")


def check_backends(n: int = 20_000) -> list[tuple[str, str, str]]:
    """Forward and gradient agreement of the gsplat and torch backends on CUDA."""
    from flows.commands.bench_raster import bench_scene
    from oscd_core.camera import Camera
    from oscd_core.render import rasterize

    g = bench_scene(n).to("cuda")
    cam = Camera.look_at([0.0, 0.0, 0.0], [0.0, 0.0, 4.0], [0.0, -1.0, 0.0], 400.0, 400.0, 252.0, 140.0, 504, 280)
    weights = torch.rand(280, 504, 3, device="cuda", generator=torch.Generator("cuda").manual_seed(0))
    out: dict[str, dict] = {}
    for backend in ("torch", "gsplat"):
        params = {k: getattr(g, k).detach().clone().requires_grad_(True)
                  for k in ("means", "log_scales", "quats", "opacity_logits", "sh")}
        gg = type(g)(params["means"], params["log_scales"], params["quats"], params["opacity_logits"],
                     params["sh"], g.ids)
        color = rasterize(gg, cam, backend=backend).color
        (color * weights).sum().backward()
        out[backend] = {"color": color.detach(), **{k: p.grad.detach() for k, p in params.items()}}
    rows = [("raster agreement", "max |colour| diff",
             f"{float((out['torch']['color'] - out['gsplat']['color']).abs().max()):.2e}")]
    for k in ("means", "opacity_logits", "sh"):
        a, b = out["torch"][k], out["gsplat"][k]
        rel = float((a - b).norm() / a.norm().clamp_min(1e-12))
        rows.append(("raster agreement", f"grad {k} rel. L2 diff", f"{rel:.2e}"))
    return rows


def check_bench_raster(work: Path) -> list[tuple[str, str, str]]:
    path = work / "raster.json"
    cmd = [sys.executable, "-m", "flows.cli", "bench", "raster", "--device", "cuda", "--json", str(path),
           "--counts", "20000,100000", "--sizes", "504x280,1008x560"]
    subprocess.run(cmd, cwd=REPO, check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    rows = []
    for s in json.loads(path.read_text())["speedups"]:
        rows.append(("bench raster", f"{s['width']}x{s['height']}, {s['n_gaussians']} Gaussians",
                     f"gsplat {s['gsplat_vs_torch_forward_backward']}x faster fwd+bwd, "
                     f"{s['gsplat_vs_torch_forward']}x fwd"))
    return rows


def scene_1008(work: Path) -> Path:
    """The first dev-suite scene, generated at 1008×560."""
    from oscd_core.synthetic import DEV_SUITE, cached_site, get_preset

    name, seed = DEV_SUITE[0]
    base = get_preset(name)
    cfg = base.model_copy(update={"name": f"{name}_1008",
                                  "capture": base.capture.model_copy(update={"width": 1008, "height": 560})})
    return cached_site(cfg, seed, cache_dir=work / "synthetic")


def check_training(scene: Path, work: Path, iterations: int) -> list[tuple[str, str, str]]:
    from oscd_core.recon.reference import reference_cameras, train_gaussians
    from oscd_core.recon.train import TrainConfig

    cams = reference_cameras(scene / "reference_scene" / "images", work / "train",
                             scene / "reference_scene" / "sparse_gt")
    cfg = TrainConfig.preset("gpu", iterations=iterations, densify_from=100, densify_until=iterations,
                             densify_every=100)
    torch.cuda.synchronize()
    res = train_gaussians(cams, cfg, progress=False)
    return [("train gpu preset", f"{iterations} it, {len(cams.cameras)} views",
             f"{res.seconds:.1f} s ({iterations / res.seconds:.1f} it/s), PSNR {res.psnr_train:.2f} dB, "
             f"{len(res.gaussians)} Gaussians")]


def check_online(scene: Path, work: Path, iterations: int) -> list[tuple[str, str, str]]:
    from oscd_core.change import ChangeConfig
    from oscd_core.eval.detect import bench_scene, train_config

    cfg = ChangeConfig.preset("gpu")
    train = train_config("gpu", iterations)
    row = bench_scene(scene, work / "detect_cache", cfg, train, refine_steps=300, offline_steps=300, speed_steps=4)
    bd = ", ".join(f"{k} {v:.1f}" for k, v in row["breakdown_ms"].items())
    return [("online loop 1008x560", f"{row['localised']}/{row['frames']} localised",
             f"{row['fps']:.2f} fps; F1 online {row['online']['f1']:.3f} refined {row['refined']['f1']:.3f}"),
            ("online loop 1008x560", "breakdown ms/frame", bd)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=REPO / "out" / "gpu_check.json")
    parser.add_argument("--iterations", type=int, default=300, help="training iterations of the gpu preset")
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print("gpu-check: no CUDA GPU is visible on this machine; nothing was checked", file=sys.stderr)
        return 1
    logging.basicConfig(level=logging.WARNING)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="oscd-gpu-check-"))
    rows: list[tuple[str, str, str]] = [("device", torch.cuda.get_device_name(0), f"torch {torch.__version__}")]
    t0 = time.perf_counter()
    for step in (lambda: check_backends(), lambda: check_bench_raster(work)):
        rows += step()
    scene = scene_1008(work)
    rows += check_training(scene, work, args.iterations)
    rows += check_online(scene, work, args.iterations)
    rows.append(("total", "wall clock", f"{time.perf_counter() - t0:.0f} s"))
    width = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    for a, b, c in rows:
        print(f"{a:<{width[0]}}  {b:<{width[1]}}  {c}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps([{"check": a, "what": b, "result": c} for a, b, c in rows], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
