"""Benchmark: growth of a site repository per inspection round (bytes on disk).

A synthetic splat of `n` Gaussians is surveyed; each round then changes a local
region holding `change_fraction` of them (half removed, half modified, as many new
ones added there) and stores `frames` online+refined masks. Growth is measured as
bytes on disk after each commit, split into the splat update and the round's frames.
`python -m storage.bench --json out/bench_storage.json` prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
from pathlib import Path

import numpy as np

from .schema import SPLAT_FIELDS, StoreSettings
from .store import CampaignStore

log = logging.getLogger(__name__)


def _synthetic_splat(rng: np.random.Generator, n: int, sh_bases: int, first_id: int = 0,
                     center=None, radius: float | None = None) -> dict[str, np.ndarray]:
    if center is None:
        means = rng.random((n, 3)).astype(np.float32)
    else:
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        means = (center + d * radius * rng.random((n, 1)) ** (1 / 3)).astype(np.float32)
    return {"means": means, "scales": rng.normal(-4, 0.3, (n, 3)).astype(np.float32),
            "quats": rng.normal(size=(n, 4)).astype(np.float32),
            "opacities": rng.normal(0, 1, n).astype(np.float32),
            "sh": rng.normal(0, 0.3, (n, sh_bases, 3)).astype(np.float32),
            "gaussian_id": np.arange(first_id, first_id + n, dtype=np.int64)}


def _local_change(rng, splat: dict, fraction: float, next_id: int) -> tuple[dict, dict]:
    """Remove half / modify half of the Gaussians nearest a random centre; add as many there."""
    n = len(splat["gaussian_id"])
    k = max(2, int(round(fraction * n)))
    center = splat["means"][rng.integers(n)]
    dist = np.linalg.norm(splat["means"] - center, axis=1)
    near = np.argsort(dist)[:k]
    removed, modified = near[: k // 2], near[k // 2:]
    out = {name: a.copy() for name, a in splat.items()}
    out["means"][modified] += rng.normal(0, 1e-3, (len(modified), 3)).astype(np.float32)
    out["opacities"][modified] -= 0.5
    keep = np.ones(n, bool)
    keep[removed] = False
    out = {name: a[keep] for name, a in out.items()}
    added = _synthetic_splat(rng, len(removed), splat["sh"].shape[1], next_id, center, float(dist[near[-1]]))
    out = {name: np.concatenate([out[name], added[name]]) for name in SPLAT_FIELDS}
    return out, {"removed": len(removed), "modified": len(modified), "added": len(removed)}


def measure_growth(n: int = 100_000, change_fraction: float = 0.02, rounds: int = 3, frames: int = 20,
                   image_size: tuple[int, int] = (270, 480), sh_degree: int = 3,
                   chunk_rows: int = 16384, root: str | Path | None = None, seed: int = 0) -> dict:
    """Bytes on disk added per round; returns a dict (see `main` for the table)."""
    rng = np.random.default_rng(seed)
    tmp = None
    if root is None:
        tmp = tempfile.TemporaryDirectory(prefix="oscd-bench-")
        root = tmp.name
    try:
        campaign = CampaignStore(root, settings=StoreSettings(chunk_rows=chunk_rows))
        site = campaign.create_site("bench")
        splat = _synthetic_splat(rng, n, (sh_degree + 1) ** 2)
        before = site.disk_bytes()
        with site.stage("reference", round=0, complete_round=True) as tx:
            tx.write_splat(splat)
        survey_bytes = site.disk_bytes() - before
        raw_splat_bytes = sum(a.nbytes for a in splat.values())
        h, w = image_size
        rows = []
        next_id = n
        for k in range(1, rounds + 1):
            b0 = site.disk_bytes()
            with site.round_writer(k, image_size, flow_run_id=f"bench-{k}", batch_frames=8) as wr:
                for i in range(frames):
                    mask = np.zeros((h, w), bool)
                    y, x = rng.integers(0, h // 2), rng.integers(0, w // 2)
                    mask[y:y + h // 4, x:x + w // 4] = True
                    wr.add(f"frame_{i:04d}", None, mask)
            with site.stage("refine", round=k) as tx:
                tx.write_masks("refined", site.view()._round(k)["masks/online"][:])
            b1 = site.disk_bytes()
            splat, change = _local_change(rng, splat, change_fraction, next_id)
            next_id += change["added"]
            with site.stage("update", round=k, complete_round=True) as tx:
                stats = tx.write_splat(splat)
            b2 = site.disk_bytes()
            rows.append({"round": k, **change, "chunks_written": stats.chunks_written,
                         "chunks_total": stats.chunks_total, "frames_bytes": b1 - b0,
                         "splat_bytes": b2 - b1, "round_bytes": b2 - b0})
        return {"n_gaussians": n, "change_fraction": change_fraction, "chunk_rows": chunk_rows,
                "sh_degree": sh_degree, "frames_per_round": frames, "image_size": list(image_size),
                "raw_splat_bytes": raw_splat_bytes, "survey_bytes": survey_bytes, "rounds": rows,
                "mean_splat_bytes_per_round": float(np.mean([r["splat_bytes"] for r in rows])),
                "mean_round_bytes": float(np.mean([r["round_bytes"] for r in rows])),
                "total_bytes": site.disk_bytes()}
    finally:
        if tmp is not None:
            tmp.cleanup()


def _table(res: dict) -> str:
    mb = 1 / 2 ** 20
    lines = [f"n={res['n_gaussians']} Gaussians (SH {res['sh_degree']}), chunk_rows={res['chunk_rows']}, "
             f"{res['change_fraction']:.0%} changed per round; raw splat {res['raw_splat_bytes'] * mb:.1f} MiB, "
             f"survey commit {res['survey_bytes'] * mb:.1f} MiB",
             f"{'round':>5} {'+/-/~':>16} {'chunks':>9} {'splat MiB':>10} {'frames MiB':>11} {'round MiB':>10}"]
    for r in res["rounds"]:
        lines.append(f"{r['round']:>5} {r['added']:>5}/{r['removed']:>4}/{r['modified']:>4} "
                     f"{r['chunks_written']:>4}/{r['chunks_total']:<4} {r['splat_bytes'] * mb:>10.2f} "
                     f"{r['frames_bytes'] * mb:>11.2f} {r['round_bytes'] * mb:>10.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=100_000)
    p.add_argument("--change", type=float, default=0.02)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--chunk-rows", type=int, nargs="+", default=[16384, 4096])
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    results = []
    for cr in args.chunk_rows:
        res = measure_growth(args.n, args.change, args.rounds, args.frames, chunk_rows=cr)
        print(_table(res))
        results.append(res)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
