"""The localisation benchmark of METHOD.md §2 (`oscd bench pose`), as plain functions.

Per dataset: SfM on the reference images → pose index (XFeat, triangulation with the SfM
poses) → localise every query with its own intrinsics; errors after a similarity
alignment of the SfM frame to ground truth (fitted on the reference camera centres).
Side by side, the anchor: pycolmap registers the same queries into the same SfM model
(SIFT, matching against the reference images, incremental registration with the
reference frames fixed). `bench_dataset` returns one row (a dict) per method.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..camera import Camera, rotation_angle_deg, scene_extent, similarity_align, undistort_colmap_model
from ..errors import InputError, OscdError
from ..io import read_colmap_model, read_image
from ..pose import Localiser, PoseConfig, build_pose_index
from ..recon.sfm import SfMConfig, run_sfm
from ..synthetic import suite_sites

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


def scene_dataset(scene: Path, work: Path | None = None) -> PoseDataset:
    """A PASLCD-layout scene with ground truth: <scene>/{reference,inference}_scene/{images,sparse_gt}."""
    ref, inf = scene / "reference_scene", scene / "inference_scene"
    work = work or Path(tempfile.mkdtemp(prefix="oscd-gt-"))
    ref_gt = read_colmap_model(ref / "sparse_gt", work / "gt_clean" / ref.name)
    inf_gt = read_colmap_model(inf / "sparse_gt", work / "gt_clean" / inf.name)
    if ref_gt.distorted or inf_gt.distorted:
        raise InputError(f"{scene}: ground-truth cameras with distortion are not supported by the bench")
    return PoseDataset(scene.name, ref / "images", ref_gt.cameras, inf / "images", inf_gt.cameras)


def suite_datasets(suite: str, cache_dir: Path | None, work: Path) -> list[PoseDataset]:
    """The pose datasets of a synthetic suite's scenes ('dev', or the held-out 'test')."""
    return [scene_dataset(Path(p), work) for p in suite_sites(suite, cache_dir=cache_dir)]


# ---------------------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------------------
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
        rot.append(rotation_angle_deg(R_gt_frame, g.R))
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
