"""`oscd bench pose`: localisation benchmark of METHOD.md §2 (issue 4).

Per dataset: SfM on the reference images → pose index (XFeat, triangulation with the
SfM poses) → localise every query with its own intrinsics; errors after a similarity
alignment of the SfM frame to ground truth (fitted on the reference camera centres).
Side by side, the anchor: pycolmap registers the same queries into the same SfM model
(SIFT, matching against the reference images, incremental registration with the
reference frames fixed).
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from oscd_core.camera import Camera, read_colmap_model, similarity_align, undistort_colmap_model
from oscd_core.errors import InputError, OscdError

log = logging.getLogger(__name__)


@dataclass
class PoseDataset:
    name: str
    ref_dir: Path                     # reference images (pinhole)
    ref_gt: dict[str, Camera]
    query_dir: Path                   # query images (pinhole)
    query_gt: dict[str, Camera]


# ---------------------------------------------------------------------------------------
# datasets
# ---------------------------------------------------------------------------------------
def _link_images(src: Path, names: list[str], dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for n in names:
        target = dst / n
        if not target.exists():
            try:
                target.symlink_to((src / n).resolve())
            except OSError:
                shutil.copy2(src / n, target)
    return dst


def lund_door_dataset(root: Path, work: Path) -> PoseDataset:
    """lund_door: 8 reference photos, 4 held-out queries (every third from the second),
    ground truth and undistortion from its colmap_ground_truth."""
    gt_dir = root / "colmap_ground_truth"
    if not gt_dir.is_dir() or not (root / "images").is_dir():
        raise InputError(f"{root} is not the lund_door folder (needs images/ and colmap_ground_truth/)")
    model, images = undistort_colmap_model(gt_dir, root / "images", work / "gt_undistorted")
    names = model.names
    queries = names[1::3]
    refs = [n for n in names if n not in queries]
    return PoseDataset(root.name, _link_images(images, refs, work / "ref_images"),
                       {n: model.cameras[n] for n in refs},
                       _link_images(images, queries, work / "query_images"),
                       {n: model.cameras[n] for n in queries})


def _read_gt(model_dir: Path, work: Path):
    """Read a ground-truth COLMAP text model; tolerates numbers written as 'np.float64(x)'
    (numpy-2 reprs) by reading a cleaned copy."""
    import re

    try:
        return read_colmap_model(model_dir)
    except InputError:
        clean = work / "gt_clean" / model_dir.parent.name
        clean.mkdir(parents=True, exist_ok=True)
        for f in model_dir.glob("*.txt"):
            (clean / f.name).write_text(re.sub(r"np\.(?:float|int)\d*\(([^()]*)\)", r"\1", f.read_text()))
        return read_colmap_model(clean)


def scene_dataset(scene: Path, work: Path | None = None) -> PoseDataset:
    """A PASLCD-layout scene with ground truth: <scene>/{reference,inference}_scene/{images,sparse_gt}."""
    ref, inf = scene / "reference_scene", scene / "inference_scene"
    work = work or Path(tempfile.mkdtemp(prefix="oscd-gt-"))
    ref_gt = _read_gt(ref / "sparse_gt", work)
    inf_gt = _read_gt(inf / "sparse_gt", work)
    if ref_gt.distorted or inf_gt.distorted:
        raise InputError(f"{scene}: ground-truth cameras with distortion are not supported by the bench")
    return PoseDataset(scene.name, ref / "images", ref_gt.cameras, inf / "images", inf_gt.cameras)


def dev_suite_datasets(cache_dir: Path | None, work: Path) -> list[PoseDataset]:
    from oscd_core.synthetic import dev_suite

    return [scene_dataset(Path(p), work) for p in dev_suite(cache_dir=cache_dir)]


# ---------------------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------------------
def scene_extent(cameras: list[Camera]) -> float:
    """3DGS convention: 1.1 × the largest distance of a camera centre from their mean."""
    C = np.stack([c.center for c in cameras])
    return float(1.1 * np.linalg.norm(C - C.mean(0), axis=1).max())


def _align(sfm: dict[str, Camera], gt: dict[str, Camera]):
    common = sorted(set(sfm) & set(gt))
    if len(common) < 3:
        raise OscdError(f"only {len(common)} reference images registered in SfM: cannot align to ground truth")
    return similarity_align(np.stack([sfm[n].center for n in common]), np.stack([gt[n].center for n in common]))


def _errors(est: dict[str, Camera], gt: dict[str, Camera], sim, extent: float) -> tuple[list[float], list[float]]:
    s, Ra, ta = sim
    rot, trans = [], []
    for n, c in est.items():
        R_gt_frame = c.R @ Ra.T
        centre = s * Ra @ c.center + ta
        g = gt[n]
        cosang = np.clip((np.trace(R_gt_frame @ g.R.T) - 1) / 2, -1, 1)
        rot.append(float(np.degrees(np.arccos(cosang))))
        trans.append(float(np.linalg.norm(centre - g.center) / extent))
    return rot, trans


def _median(v) -> float | None:
    return float(np.median(v)) if len(v) else None


def _row(name, method, frames, est, gt, sim, extent, ms, breakdown) -> dict:
    rot, trans = _errors(est, gt, sim, extent)
    return {"name": name, "method": method, "frames": frames, "localised": len(est),
            "rot_err_deg_median": _median(rot), "trans_err_rel_median": _median(trans),
            "ms_per_frame_median": _median(ms), "ms_breakdown": breakdown}


def pycolmap_anchor(sfm_work: Path, ds: PoseDataset, pairs: list[tuple[str, str]], out: Path,
                    num_threads: int = -1) -> tuple[dict[str, Camera], float]:
    """Register the queries into the reference SfM model with pycolmap itself. Returns
    (query name → camera in the SfM frame, seconds for the whole batch)."""
    import pycolmap

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    db = out / "database.db"
    shutil.copy2(sfm_work / "database.db", db)
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        q_names = sorted(ds.query_gt)
        for n in q_names:   # each query with its own (ground-truth) calibration
            c = ds.query_gt[n]
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = "PINHOLE"
            reader.camera_params = f"{c.fx},{c.fy},{c.cx},{c.cy}"
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.num_threads = num_threads
            pycolmap.extract_features(db, ds.query_dir, image_names=[n],
                                      camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                      extraction_options=extraction, device=pycolmap.Device.cpu)
        pair_file = out / "pairs.txt"
        pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pair_file)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = num_threads
        pycolmap.match_image_pairs(db, matching_options=matching, pairing_options=pairing,
                                   device=pycolmap.Device.cpu)
        options = pycolmap.IncrementalPipelineOptions()
        options.fix_existing_frames = True
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
        options.extract_colors = False
        options.num_threads = num_threads
        (out / "sparse").mkdir(exist_ok=True)
        # one folder holding both image sets (only names are used: colours are off)
        models = pycolmap.incremental_mapping(db, ds.query_dir, out / "sparse", options,
                                              input_path=sfm_work / "sparse_best")
    finally:
        pycolmap.logging.minloglevel = old
    seconds = time.perf_counter() - t0
    if not models:
        return {}, seconds
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    est = {}
    for im in rec.images.values():
        if im.name in ds.query_gt and im.has_pose:
            pose = im.cam_from_world()
            est[im.name] = ds.query_gt[im.name].with_pose(np.asarray(pose.rotation.matrix()),
                                                          np.asarray(pose.translation))
    return est, seconds


def bench_dataset(ds: PoseDataset, work: Path, preset: str, anchor: bool = True) -> list[dict]:
    """Run one dataset: our localiser and the pycolmap anchor. Returns two rows."""
    from oscd_core.io import read_image
    from oscd_core.pose import Localiser, PoseConfig, build_pose_index
    from oscd_core.recon.sfm import SfMConfig, run_sfm

    sfm_work = work / "sfm"
    sfm = run_sfm(ds.ref_dir, sfm_work, SfMConfig.preset(preset))
    sim = _align(sfm.cameras, ds.ref_gt)
    extent = scene_extent(list(ds.ref_gt.values()))
    config = PoseConfig.preset(preset)
    ref_names = sfm.names
    index = build_pose_index([sfm.images_dir / n for n in ref_names], [sfm.cameras[n] for n in ref_names],
                             config, names=ref_names)
    loc = Localiser(index, config)
    est, ms, parts, candidates = {}, [], {"descriptors": [], "retrieval": [], "pose": []}, {}
    q_names = sorted(ds.query_gt)
    sizes = set()
    for n in q_names:
        img = read_image(ds.query_dir / n)   # decoding is not part of the per-frame time
        sizes.add(f"{img.shape[1]}x{img.shape[0]}")
        res = loc.localise(img, ds.query_gt[n])
        ms.append(sum(res.timings_ms.values()))
        for k in parts:
            parts[k].append(res.timings_ms.get(k, 0.0))
        candidates[n] = res.candidates
        if res.ok:
            est[n] = res.camera
        else:
            log.info("%s/%s unlocalised: %s", ds.name, n, res.reason)
    rows = [_row(ds.name, "oscd-xfeat", len(q_names), est, ds.query_gt, sim, extent, ms,
                 {k: _median(v) for k, v in parts.items()})]
    rows[0]["query_size"] = ",".join(sorted(sizes))
    rows[0]["index"] = index.summary()
    rows[0]["sfm_registered"] = f"{len(sfm.cameras)}/{sfm.num_input_images}"
    if anchor:
        # the same queries, SIFT-matched against every reference (≤ 20) or the 10 best of our shortlist
        pairs = []
        for n in q_names:
            refs = ref_names if len(ref_names) <= 20 else (candidates[n] or ref_names)[:10]
            pairs += [(n, r) for r in refs]
        try:
            a_est, seconds = pycolmap_anchor(sfm_work, ds, pairs, work / "anchor")
        except Exception as exc:
            log.warning("%s: pycolmap anchor failed: %s", ds.name, exc)
            a_est, seconds = {}, float("nan")
        row = _row(ds.name, "pycolmap-register", len(q_names), a_est, ds.query_gt, sim, extent,
                   [seconds * 1e3 / max(len(q_names), 1)], {"batch_total_ms": seconds * 1e3})
        row["timing"] = "batch (SIFT + matching + registration) / frames"
        rows.append(row)
    return rows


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
        suite: Optional[str] = typer.Option(None, "--suite", help="synthetic suite to run ('dev')"),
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
        if suite not in (None, "dev"):
            raise InputError(f"unknown suite {suite!r}; the available suite is 'dev'")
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
            if suite == "dev":
                for ds in dev_suite_datasets(cache_dir, workdir):
                    rows += bench_dataset(ds, workdir / ds.name, preset, anchor)
        finally:
            if tmp is not None:
                tmp.cleanup()
        print_table(rows)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps({"datasets": rows, "preset": preset,
                                         "torch_threads": torch.get_num_threads()}, indent=2))
        typer.echo(f"wrote {json_path}")
