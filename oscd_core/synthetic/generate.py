"""Generate a synthetic inspection site on disk: the benchmark with exact ground truth (issue 3).

`generate_site(preset, seed, out, rounds)` renders the reference survey and one
inspection capture per round, with ground-truth poses (COLMAP text), per-view depth,
change masks and a manifest, in the PASLCD-online layout of ARCHITECTURE.md
(see design.md for the exact layout). `dev_suite()` returns the six cached scenes of
the `dev` benchmark suite, `suite_sites("test")` six held-out ones of the same kinds.
Same preset + seed → byte-identical files.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import logging
import os
import time
from dataclasses import replace
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from tqdm import tqdm

from ..camera import Camera, write_colmap_text
from ..errors import InputError
from ..io import write_folder_atomically
from .changes import sample_distractors, sample_round_changes
from .presets import SynthConfig, get_preset
from .raycast import DeviceTextures, Illumination, expose, id_depth, render_view
from .scene import SiteState, build_site, changed_object_ids
from .trajectory import inference_cameras, intrinsics, reference_cameras

log = logging.getLogger(__name__)

GENERATOR = "oscd_core.synthetic"
GENERATOR_VERSION = "1.0"
MANIFEST = "manifest.json"

# the `dev` benchmark suite: (preset, seed); PASLCD-like mix of indoor/outdoor × ff/360
DEV_SUITE: tuple[tuple[str, int], ...] = (
    ("bench_indoor_ff", 11), ("bench_indoor_ff", 12), ("bench_indoor_360", 13),
    ("bench_outdoor_ff", 14), ("bench_outdoor_360", 15), ("bench_outdoor_360", 16),
)
#: held-out scenes: the dev suite's six kinds with other seeds, so that a bench on them says whether
#: what was tuned on `dev` holds on scenes it never saw (README, "Suites")
TEST_SUITE: tuple[tuple[str, int], ...] = (
    ("bench_indoor_ff", 21), ("bench_indoor_ff", 22), ("bench_indoor_360", 23),
    ("bench_outdoor_ff", 24), ("bench_outdoor_360", 25), ("bench_outdoor_360", 26),
)
SUITES: dict[str, tuple[tuple[str, int], ...]] = {"dev": DEV_SUITE, "test": TEST_SUITE}


def _png(path: Path, rgb_or_gray: np.ndarray) -> None:
    img = rgb_or_gray if rgb_or_gray.ndim == 2 else cv2.cvtColor(rgb_or_gray, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 6]):
        raise InputError(f"cannot write {path}: check the output folder is writable")


def backproject(cam: Camera, depth: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """World points of pixels (rows, cols) with z-depth `depth[rows, cols]`."""
    z = depth[rows, cols].astype(np.float64)
    xc = np.stack([(cols + 0.5 - cam.cx) / cam.fx * z, (rows + 0.5 - cam.cy) / cam.fy * z, z], 1)
    return (xc - cam.t) @ cam.R


def _sample_points(cams, depths, images, n_total, rng):
    per = max(1, n_total // max(1, len(cams)))
    pts, cols = [], []
    for cam, d, im in zip(cams, depths, images):
        valid = np.flatnonzero(d.reshape(-1) > 0)
        if valid.size == 0:
            continue
        pick = np.sort(rng.choice(valid, size=min(per, valid.size), replace=False))
        r, c = np.divmod(pick, d.shape[1])
        pts.append(backproject(cam, d, r, c))
        cols.append(im[r, c])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return np.concatenate(pts), np.concatenate(cols).astype(np.uint8)


@contextlib.contextmanager
def _torch_single_thread():
    """One torch thread per worker: the generator parallelises over views instead, which
    scales far better than intra-op threads for its many mid-sized tensor ops."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def n_workers() -> int:
    env = os.environ.get("OSCD_SYNTH_WORKERS")
    return max(1, int(env)) if env else max(1, min(4, os.cpu_count() or 1))


def _render_capture(state: SiteState, cams: list[Camera], names: list[str], tex: DeviceTextures,
                    illums: list[Illumination], seeds: list, folder: Path, ss: int, device: str, desc: str,
                    pre: SiteState | None = None):
    """Render and write images and depth of one capture; returns (images, depths, ids, ids_pre)."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(parents=True, exist_ok=True)

    def one(i):
        lin, oid, depth = render_view(state, cams[i], tex, ss, device)
        img = expose(lin, illums[i], np.random.default_rng(seeds[i]))
        ipre = id_depth(pre, cams[i], device)[0] if pre is not None else None
        return img, depth, oid, ipre

    images, depths, ids, ids_pre = [], [], [], []
    with _torch_single_thread(), ThreadPoolExecutor(n_workers()) as pool:
        for i, (img, depth, oid, ipre) in enumerate(tqdm(pool.map(one, range(len(cams))), total=len(cams),
                                                         desc=desc, unit="view", disable=None, leave=False)):
            _png(folder / "images" / f"{names[i]}.png", img)
            np.save(folder / "depth" / f"{names[i]}.npy", depth)
            images.append(img)
            depths.append(depth)
            ids.append(oid)
            ids_pre.append(ipre)
    return images, depths, ids, ids_pre


def _config_hash(config: SynthConfig) -> str:
    return hashlib.sha256(config.model_dump_json().encode()).hexdigest()[:16]


def _layout_doc(rounds: int, resurvey: bool = False) -> dict:
    return {
        "reference": "reference_scene/{images/*.png, depth/*.npy, sparse_gt/ (COLMAP text, PINHOLE, with points)}",
        "rounds": ("single round: inference_scene/ and gt_mask/ at the top level (PASLCD layout)" if rounds == 1
                   else "round_NNN/{inference_scene/, gt_mask/}; round k changes the state left by round k-1"
                   + ("; round_NNN/reference_scene/ (k >= 2): the survey retaken on the state round k-1 left"
                      if resurvey else "")),
        "gt_mask": "PNG 0/255, same basenames as the inference images; 255 = first-hit surface of a changed "
                   "object before or after the round",
        "depth": "float32 z-depth in metres along the camera axis at pixel centres; 0 = no surface (sky)",
        "world": "metres, +z up, ground at z = 0; poses are world-to-camera (COLMAP/OpenCV)",
    }


def generate_site(preset: str | SynthConfig, seed: int, out: str | Path, rounds: int = 1,
                  preview: bool = False, device: str = "cpu", inference_views: int | None = None,
                  resurvey: bool = False) -> Path:
    """Generate one synthetic site (reference + `rounds` inspection rounds) into `out`.

    `inference_views`: a long round (issue 13): each round is captured along the same
    inspection path with this many views instead of `capture.n_inference`, with the same
    changes and distractors as the preset's site of this seed (they are drawn with the
    preset's views, as without the option; only the per-view exposure jitter is drawn per
    view). None: the preset's output, unchanged.

    `resurvey`: each round k ≥ 2 also gets `round_NNN/reference_scene/`, the survey retaken on
    the state round k−1 left (the survey's cameras, light and sensor noise; only the objects
    differ), so every round folder is a PASLCD-online scene of its own. Detection against it is
    the ceiling a scene update can give round k (README, "Scene update"). Changes nothing else.

    `out` must be missing, empty or an earlier output of this generator (it is replaced)."""
    config = get_preset(preset)
    if rounds < 1:
        raise InputError(f"--rounds must be at least 1 (got {rounds})")
    out = Path(out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MANIFEST).is_file())):
        raise InputError(f"{out} exists and is not an earlier synthetic site; choose an empty or new folder")
    t0 = time.perf_counter()
    write_site_atomically(out, lambda tmp: _generate(config, seed, tmp, rounds, device, inference_views, resurvey),
                          preview)
    log.info("synthetic site %s seed %d (%d round(s)) written to %s in %.1f s", config.name, seed, rounds, out,
             time.perf_counter() - t0)
    return out


def write_site_atomically(out: Path, build: Callable[[Path], dict], preview: bool = False) -> dict:
    """Write a site with `build(folder) -> manifest` into a temporary sibling of `out`, then
    replace `out` with it: a failure or a kill never leaves a half-written site."""

    def build_site(tmp: Path) -> dict:
        manifest = build(tmp)
        if preview:
            write_preview(tmp, manifest)
        return manifest

    return write_folder_atomically(out, build_site)


def _generate(config: SynthConfig, seed: int, out: Path, rounds: int, device: str,
              inference_views: int | None = None, resurvey: bool = False) -> dict:
    cap = config.capture
    state, bank = build_site(config, np.random.default_rng([seed, 0]))
    tex = DeviceTextures(bank, device)
    initial = state

    # -- reference survey ------------------------------------------------------------------
    ref_cams = reference_cameras(config, state)
    ref_names = [f"ref_{i:04d}" for i in range(len(ref_cams))]
    ref_il = [Illumination(noise_sigma=config.distractors.reference_noise)] * len(ref_cams)

    def survey(site: SiteState, ref_dir: Path, desc: str) -> int:
        """Render the survey's views of `site` under the survey's light into `ref_dir`; its point count."""
        imgs, depths, _, _ = _render_capture(replace(site, light=initial.light), ref_cams, ref_names, tex, ref_il,
                                             [[seed, 0, i] for i in range(len(ref_cams))], ref_dir,
                                             cap.supersample, device, desc)
        pts, cols = _sample_points(ref_cams, depths, imgs, cap.n_reference_points,
                                   np.random.default_rng([seed, 0, 1]))
        write_colmap_text(ref_dir / "sparse_gt", {f"{n}.png": c for n, c in zip(ref_names, ref_cams)}, pts, cols)
        return len(pts)

    n_points = survey(state, out / "reference_scene", "reference")

    # -- inspection rounds -----------------------------------------------------------------
    round_docs, all_changes, all_distractors = [], [], []
    for k in range(1, rounds + 1):
        rng = np.random.default_rng([seed, k])
        rdir_rel = "." if rounds == 1 else f"round_{k:03d}"
        rdir = out / rdir_rel
        if resurvey and k > 1:
            survey(state, rdir / "reference_scene", f"resurvey before round {k}")
        path_rng = copy.deepcopy(rng)
        cams = inference_cameras(config, state, rng)
        with _torch_single_thread():
            changed_state, changes = sample_round_changes(config, state, cams, rng, k, device)
        light, base_il, distractors = sample_distractors(config, changed_state, rng)
        if inference_views is not None:   # the same path (same draws), sampled with more views
            long_cfg = config.model_copy(update={"capture": config.capture.model_copy(
                update={"n_inference": int(inference_views)})})
            cams = inference_cameras(long_cfg, state, path_rng)
        names = [f"inf_{i:04d}" for i in range(len(cams))]
        post = replace(changed_state, light=light)
        jitter = config.distractors.per_view_exposure
        ils = [Illumination(base_il.exposure * float(1 + rng.uniform(-jitter, jitter)), base_il.white_balance,
                            base_il.gamma, base_il.noise_sigma) for _ in cams]
        imgs, depths, ids_post, ids_pre = _render_capture(post, cams, names, tex, ils,
                                                          [[seed, k, i] for i in range(len(cams))],
                                                          rdir / "inference_scene", cap.supersample, device,
                                                          f"round {k}", pre=state)
        changed = changed_object_ids(state, post)
        if changed != {c.object_id for c in changes}:   # the log and the state diff must agree
            raise RuntimeError(f"change log {sorted(c.object_id for c in changes)} != state diff {sorted(changed)}")
        (rdir / "gt_mask").mkdir(parents=True, exist_ok=True)
        vis = {c.object_id: {} for c in changes}
        ids_arr = np.array(sorted(changed)) if changed else np.zeros(0, int)
        for name, ipre, ip in zip(names, ids_pre, ids_post):
            mask = np.isin(ipre, ids_arr) | np.isin(ip, ids_arr)
            _png(rdir / "gt_mask" / f"{name}.png", (mask * 255).astype(np.uint8))
            for oid in vis:
                npx = int(((ipre == oid) | (ip == oid)).sum())
                if npx:
                    vis[oid][f"{name}.png"] = npx
        ipts, icols = _sample_points(cams, depths, imgs, cap.n_reference_points // 4, np.random.default_rng([seed, k, 1]))
        write_colmap_text(rdir / "inference_scene" / "sparse_gt", {f"{n}.png": c for n, c in zip(names, cams)},
                          ipts, icols)
        cdocs = []
        for c in changes:
            d = c.to_dict()
            d["visible_in"] = vis[c.object_id]
            d["n_views"] = sum(1 for v in vis[c.object_id].values() if v >= config.changes.min_pixels)
            cdocs.append(d)
        for d in distractors:
            d["round"] = k
        all_changes += cdocs
        all_distractors += distractors
        round_docs.append({
            "round": k, "dir": rdir_rel,
            "inference_dir": str(Path(rdir_rel) / "inference_scene"), "gt_mask_dir": str(Path(rdir_rel) / "gt_mask"),
            "views": [f"{n}.png" for n in names], "changes": cdocs, "distractors": distractors,
            **({"reference_dir": str(Path(rdir_rel) / "reference_scene")} if resurvey and k > 1 else {}),
            "light": post.light.to_dict(), "objects": [o.to_dict() for o in post.objects],
        })
        log.info("round %d: %d changes (%s)", k, len(changes), ", ".join(c.kind for c in changes))
        state = post

    manifest = {
        "generator": GENERATOR, "generator_version": GENERATOR_VERSION, "config_hash": _config_hash(config),
        "preset": config.name, "seed": seed, "n_rounds": rounds, "config": config.model_dump(mode="json"),
        **({} if inference_views is None else {"inference_views": int(inference_views)}),
        "image_size": [cap.width, cap.height], "intrinsics": intrinsics(config), "layout": _layout_doc(rounds, resurvey),
        "reference": {"dir": "reference_scene", "views": [f"{n}.png" for n in ref_names], "n_points": int(n_points),
                      "light": initial.light.to_dict(), "objects": [o.to_dict() for o in initial.objects]},
        "textures": list(bank.names),
        "rounds": round_docs, "changes": all_changes, "distractors": all_distractors,
    }
    with open(out / MANIFEST, "w") as f:
        json.dump(manifest, f, indent=1, sort_keys=False)
        f.write("\n")
    return manifest


# ---------------------------------------------------------------------------------------
# reading back, the cached suite, the preview
# ---------------------------------------------------------------------------------------
def load_manifest(site: str | Path) -> dict:
    path = Path(site) / MANIFEST
    if not path.is_file():
        raise InputError(f"no {MANIFEST} in {site}: not a synthetic site (generate one with `oscd synth`)")
    with open(path) as f:
        return json.load(f)


def round_dirs(site: str | Path) -> list[Path]:
    """The folders holding `inference_scene/` and `gt_mask/` of each round, in order."""
    site = Path(site)
    return [site / r["dir"] for r in load_manifest(site)["rounds"]]


def cache_root() -> Path:
    base = os.environ.get("OSCD_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "oscd") / "synthetic"


def cached_site(preset: str | SynthConfig, seed: int, rounds: int = 1, cache_dir: Path | None = None,
                resurvey: bool = False) -> Path:
    """A generated site from the cache, (re)generated when missing or made by another version
    (`resurvey`: or without the resurveys, which add files and change no other)."""
    config = get_preset(preset)
    root = Path(cache_dir) if cache_dir is not None else cache_root()
    path = root / (f"{config.name}_s{seed}" + ("" if rounds == 1 else f"_r{rounds}"))
    try:
        m = load_manifest(path)
        ok = (m.get("generator_version") == GENERATOR_VERSION and m.get("config_hash") == _config_hash(config)
              and m.get("seed") == seed and m.get("n_rounds") == rounds
              and (not resurvey or all("reference_dir" in r for r in m["rounds"][1:])))
    except (InputError, ValueError, OSError):
        ok = False
    if not ok:
        log.info("generating cached synthetic site %s", path)
        generate_site(config, seed, path, rounds, resurvey=resurvey)
    return path


def check_suite(name: str) -> str:
    """`name` when it names a suite of `SUITES`, else one clear InputError."""
    if name not in SUITES:
        raise InputError(f"unknown suite {name!r}; use one of {', '.join(map(repr, SUITES))}")
    return name


def suite_sites(name: str, cache_dir: Path | None = None) -> list[Path]:
    """The scenes of a named suite (`SUITES`: 'dev', the held-out 'test'), generated on
    demand and cached under `cache_dir` (default `$OSCD_CACHE/synthetic` or
    `~/.cache/oscd/synthetic`)."""
    return [cached_site(p, s, 1, cache_dir) for p, s in SUITES[check_suite(name)]]


def dev_suite(cache_dir: Path | None = None) -> list[Path]:
    """The six scenes of the `dev` suite (see DEV_SUITE)."""
    return suite_sites("dev", cache_dir)


def write_preview(site: str | Path, manifest: dict | None = None, n: int = 6) -> Path:
    """Contact sheet `<site>/preview.png`: reference views, then per round inference views
    and the same views with the GT mask overlaid in red."""
    site = Path(site)
    manifest = manifest or load_manifest(site)
    W, H = manifest["image_size"]
    scale = 1.0 if W <= 200 else 0.5
    tw, th = int(W * scale), int(H * scale)

    def pick(lst):
        idx = np.linspace(0, len(lst) - 1, min(n, len(lst))).round().astype(int)
        return [lst[i] for i in idx]

    def load(p):
        im = cv2.imread(str(p), cv2.IMREAD_COLOR)
        return cv2.resize(im, (tw, th), interpolation=cv2.INTER_AREA)

    def label(im, text):
        cv2.putText(im, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(im, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        return im

    rows = [[label(load(site / "reference_scene" / "images" / v), f"ref {v[:-4]}")
             for v in pick(manifest["reference"]["views"])]]
    for r in manifest["rounds"]:
        views = pick(r["views"])
        inf = [load(site / r["inference_dir"] / "images" / v) for v in views]
        rows.append([label(im.copy(), f"r{r['round']} {v[:-4]}") for im, v in zip(inf, views)])
        over = []
        for im, v in zip(inf, views):
            m = cv2.imread(str(site / r["gt_mask_dir"] / v), cv2.IMREAD_GRAYSCALE)
            m = cv2.resize(m, (tw, th), interpolation=cv2.INTER_NEAREST) > 127
            o = im.copy()
            o[m] = (0.45 * o[m] + 0.55 * np.array([0, 0, 255])).astype(np.uint8)
            cnt, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(o, cnt, -1, (0, 255, 255), 1)
            over.append(label(o, f"gt {int(m.mean() * 100)}%"))
        rows.append(over)
    width = max(len(r) for r in rows)
    blank = np.zeros((th, tw, 3), np.uint8)
    sheet = np.concatenate([np.concatenate(r + [blank] * (width - len(r)), 1) for r in rows], 0)
    path = site / "preview.png"
    cv2.imwrite(str(path), sheet)
    return path
