"""The campaign flows (Prefect 3): `reference_survey` and `inspection_round` (ARCHITECTURE.md,
"Orchestration"; METHOD.md §1–4).

Orchestration only: each flow opens the site, holds its writer lock for the whole run
(a second writer gets one clear StoreError) and calls the task wrappers of `tasks` in
order. Heavy tasks are cached on INPUTS + TASK_SOURCE with persisted results, so
re-running a failed flow (`oscd retry`) skips the stages that finished.
Flow parameters are plain strings and numbers, so a flow run can be re-run from its
recorded parameters and served as a deployment.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from prefect import flow
from prefect.runtime import flow_run

import tasks
from tasks import FrameSource, RoundConfig, SurveyConfig, steps

SURVEY_FLOW = "reference-survey"
ROUND_FLOW = "inspection-round"


def _run_id() -> str | None:
    rid = flow_run.get_id()
    return str(rid) if rid else None


def folder_fingerprint(folder: str | Path) -> str:
    """Names, sizes and mtimes of the images of a folder: a cache key for its contents."""
    h = hashlib.sha256()
    for p in steps.list_images(folder):
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def _workdir(store: str, site: str) -> str:
    local = not any(store.startswith(p) for p in ("s3://", "gs://", "gcs://", "az://"))
    base = Path(store) / ".work" / site if local else Path(os.environ.get("TMPDIR", "/tmp")) / "oscd-work" / site
    return str(base / "sfm")


@flow(name=SURVEY_FLOW, description="SfM → reference 3DGS → pose index → commit (tag round-000)")
def reference_survey(site: str, images: str, store: str, colmap: str | None = None, name: str | None = None,
                     sfm: str = "cpu", train: str | dict = "cpu", pose: str = "cpu") -> dict:
    """Survey a site: reconstruct its reference scene from `images` and commit it."""
    run_id = _run_id()
    config = SurveyConfig(sfm=sfm, train=train, pose=pose)
    s = steps.open_site(store, site, create=True, name=name)
    with s.writing(owner=run_id):
        cams = tasks.reconstruct_cameras(str(images), colmap, _workdir(store, site), config.sfm,
                                         folder_fingerprint(images))
        trained = tasks.train_reference.submit(cams, config.train)
        index = tasks.build_pose_index.submit(cams, config.pose)
        snapshot = tasks.commit_reference(s, trained, index, cams, run_id, steps.config_hash(config),
                                          {"cameras_s": cams.seconds})
        result = trained.result()
    return {"site": site, "snapshot_id": snapshot, "gaussians": len(result.gaussians),
            "psnr_train": result.psnr_train, "psnr_heldout": result.psnr_heldout, "images": len(cams.cameras)}


@flow(name=ROUND_FLOW, description="online detection (frames as they arrive) → post-refinement → commit + tag")
def inspection_round(site: str, source: str, store: str, round: int | None = None, watch: bool = False,
                     stop_marker: str = steps.STOP_MARKER, count: int | None = None, timeout: float | None = None,
                     gt: str | None = None, change: str | dict = "cpu", refine_steps: int | None = None,
                     batch_frames: int = 8) -> dict:
    """Run inspection round `round` (default: the next) of a site on the frames of `source`."""
    run_id = _run_id()
    s = steps.open_site(store, site)
    src = FrameSource(folder=str(source), watch=watch, stop_marker=stop_marker, count=count, timeout=timeout,
                      gt_dir=gt)
    config = RoundConfig(change=change, refine_steps=refine_steps, batch_frames=batch_frames)
    with s.writing(owner=run_id):
        k = round or steps.next_round(s)
        snapshot = steps.reference_snapshot(s, k)
        outcome = tasks.detect_online(s, k, snapshot, src, config, run_id)
        refined = tasks.refine(s, snapshot, outcome, config)
        metrics = tasks.commit_round(s, k, outcome, refined, src, run_id, steps.config_hash(config),
                                     {"online_s": outcome.seconds})
    return {"site": site, "round": k, "frames": outcome.frames, "localised": outcome.localised,
            **{key: v for key, v in metrics.items() if key != "per_frame"}}


FLOWS = {SURVEY_FLOW: reference_survey, ROUND_FLOW: inspection_round}
