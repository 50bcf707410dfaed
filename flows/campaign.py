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
from contextlib import ExitStack, contextmanager, nullcontext
from pathlib import Path

from prefect import flow
from prefect.runtime import flow_run

import tasks
from flows import ops
from oscd_core.io import list_images
from tasks import FrameSource, RoundConfig, SurveyConfig, steps

SURVEY_FLOW = "reference-survey"
ROUND_FLOW = "inspection-round"


def dask_task_runner(dask: str | None, gpus: int = 1):
    """A prefect-dask task runner: "local" = a LocalCluster of one worker process holding
    `gpus` units of the `GPU` resource, else the address of a Dask scheduler (whose
    workers declare `--resources GPU=n`). None: Prefect's default thread pool."""
    if not dask:
        return None
    try:
        from prefect_dask import DaskTaskRunner
    except ImportError:
        from oscd_core.errors import InputError

        raise InputError("running stages on Dask needs prefect-dask: pip install 'oscd[dask]'") from None
    if dask == "local":
        return DaskTaskRunner(cluster_kwargs={"n_workers": 1, "threads_per_worker": 1, "processes": True,
                                              "resources": {"GPU": gpus}, "dashboard_address": None})
    return DaskTaskRunner(address=dask)


def _on_dask() -> bool:
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    return ctx is not None and type(ctx.task_runner).__name__ == "DaskTaskRunner"


def gpu_stage():
    """Around the `.submit()` of a GPU stage: on Dask it needs one `GPU` resource unit, so
    two GPU stages never share a card; elsewhere a no-op."""
    if not _on_dask():
        return nullcontext()
    import dask

    return dask.annotate(resources={"GPU": 1})


@contextmanager
def one_writer(site, run_id: str | None):
    """At most one flow per site: the site's flow lock for the whole run, plus the store's
    writer lock when the stages run in this process (on Dask the stages, in other
    processes, take the store lock per stage)."""
    with ExitStack() as stack:
        stack.enter_context(steps.flow_lock(site, run_id))
        if not _on_dask():
            stack.enter_context(site.writing(owner=run_id))
        yield site


def _run_id() -> str | None:
    rid = flow_run.get_id()
    return str(rid) if rid else None


def folder_fingerprint(folder: str | Path) -> str:
    """Names, sizes and mtimes of the images of a folder: a cache key for its contents."""
    h = hashlib.sha256()
    for p in list_images(folder):
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def _workdir(store: str, site: str) -> str:
    local = not any(store.startswith(p) for p in ("s3://", "gs://", "gcs://", "az://"))
    base = Path(store) / ".work" / site if local else Path(os.environ.get("TMPDIR", "/tmp")) / "oscd-work" / site
    return str(base)


@flow(name=SURVEY_FLOW, description="SfM → reference 3DGS → pose index → commit (tag round-000)")
def reference_survey(site: str, images: str, store: str, colmap: str | None = None, name: str | None = None,
                     sfm: str = "cpu", train: str | dict = "cpu", pose: str = "cpu") -> dict:
    """Survey a site: reconstruct its reference scene from `images` and commit it."""
    run_id = _run_id()
    config = SurveyConfig(sfm=sfm, train=train, pose=pose)
    s = steps.open_site(store, site, create=True, name=name)
    with ops.site_slot(site), one_writer(s, run_id):
        cams = tasks.reconstruct_cameras(str(images), colmap, _workdir(store, site), config.sfm,
                                         folder_fingerprint(images))
        with gpu_stage():
            trained = tasks.train_reference.submit(cams, config.train)
        index = tasks.build_pose_index.submit(cams, config.pose)
        result, pose_index = trained.result(), index.result()   # raise a failed stage's error here
        snapshot = tasks.commit_reference(s, result, pose_index, cams, run_id, steps.config_hash(config),
                                          {"cameras_s": cams.seconds, "train_s": result.seconds})
    return {"site": site, "snapshot_id": snapshot, "gaussians": len(result.gaussians),
            "psnr_train": result.psnr_train, "psnr_heldout": result.psnr_heldout, "images": len(cams.cameras)}


@flow(name=ROUND_FLOW, description="online detection (frames as they arrive) → post-refinement → scene update "
                                   "→ commit + tag")
def inspection_round(site: str, source: str, store: str, round: int | None = None, watch: bool = False,
                     stop_marker: str = steps.STOP_MARKER, count: int | None = None, timeout: float | None = None,
                     gt: str | None = None, change: str | dict = "cpu", refine_steps: int | None = None,
                     batch_frames: int = 8, update: bool = True, update_preset: str | dict = "cpu") -> dict:
    """Run inspection round `round` (default: the next) of a site on the frames of `source`;
    `update=False` skips the scene update (round k+1 then compares against round k-1's scene)."""
    run_id = _run_id()
    s = steps.open_site(store, site)
    src = FrameSource(folder=str(source), watch=watch, stop_marker=stop_marker, count=count, timeout=timeout,
                      gt_dir=gt)
    config = RoundConfig(change=change, refine_steps=refine_steps, batch_frames=batch_frames)
    with ops.site_slot(site), one_writer(s, run_id):
        k = round or steps.next_round(s)
        snapshot = steps.reference_snapshot(s, k)
        with gpu_stage():
            outcome = tasks.detect_online.submit(s, k, snapshot, src, config, run_id).result()
        with gpu_stage():
            refined = tasks.refine.submit(s, snapshot, outcome, config).result()
        updated = None
        if update:
            with gpu_stage():
                updated = tasks.update_scene.submit(s, k, snapshot, refined, src, update_preset).result()
        cfg_hash = steps.round_config_hash(config)
        metrics = tasks.commit_round(s, k, outcome, refined, src, run_id, cfg_hash, {"online_s": outcome.seconds},
                                     updated)
        ops.publish_round(s, k, metrics)
    return {"site": site, "round": k, "frames": outcome.frames, "localised": outcome.localised,
            **{key: v for key, v in metrics.items() if key not in ("per_frame", "inputs")}}


FLOWS = {SURVEY_FLOW: reference_survey, ROUND_FLOW: inspection_round}
