"""tasks: thin Prefect task wrappers around the plain stage functions of `tasks.steps`.

A wrapper adds only what Prefect is for (STYLE.md): a cache policy (INPUTS + TASK_SOURCE
with persisted results for the heavy stages, so a re-run after a failure skips the
stages that finished), retries where a stage can be flaky (store I/O), and logging.
No business logic here: each wrapper calls one function of `tasks.steps`.
"""

from __future__ import annotations

from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import INPUTS, NO_CACHE, TASK_SOURCE, CacheKeyFnPolicy
from prefect.utilities.hashing import hash_objects

from oscd_core.errors import OscdError

from . import steps
from .artifacts import round_progress
from .steps import FrameSource, OnlineOutcome, RoundConfig, ReferenceCameras, SurveyConfig

#: heavy stages: cached on their inputs and on the task's code, results persisted
CACHED = INPUTS + TASK_SOURCE
#: the same, ignoring which flow run asks (a re-run of a failed round hits the cache)
CACHED_ACROSS_RUNS = (INPUTS - "flow_run_id") + TASK_SOURCE


def _outcome_inputs_key(context, parameters: dict[str, Any]) -> str | None:
    """The inputs' hash with an `OnlineOutcome` stood for by its identity (`OnlineOutcome.key`):
    its ChangeState does not hash the same once the result is persisted and read back, so
    the stages after detection missed the cache on a re-run and were recomputed."""
    return hash_objects({k: v.key() if isinstance(v, OnlineOutcome) else v for k, v in parameters.items()},
                        raise_on_failure=True)


#: the stages after detection (their inputs hold the online outcome): cached as CACHED
AFTER_DETECTION = CacheKeyFnPolicy(cache_key_fn=_outcome_inputs_key) + TASK_SOURCE


def not_user_error(task, task_run, state) -> bool:
    """Retry condition: retry unexpected failures, never a user error (OscdError)."""
    exc = getattr(state, "data", None)
    if not isinstance(exc, BaseException):
        try:
            exc = state.result(raise_on_failure=False)
        except Exception:  # noqa: BLE001 - a result that cannot be read: retry
            return True
    return not isinstance(exc, OscdError)


@task(name="reconstruct-cameras", cache_policy=CACHED, persist_result=True, retries=1,
      retry_delay_seconds=1, retry_condition_fn=not_user_error)
def reconstruct_cameras(images_dir: str, colmap_dir: str | None, workdir: str, sfm_preset: str,
                        fingerprint: str) -> ReferenceCameras:
    """SfM (or the given COLMAP model); `fingerprint` of the image folder keys the cache."""
    get_run_logger().info("cameras of %s from %s", images_dir, colmap_dir or "SfM")
    return steps.reconstruct_cameras(images_dir, colmap_dir, workdir, sfm_preset)


@task(name="train-reference", cache_policy=CACHED, persist_result=True)
def train_reference(cams: ReferenceCameras, train_preset: str):
    get_run_logger().info("training the reference 3DGS on %d images (preset %s)", len(cams.cameras), train_preset)
    result = steps.train_reference_scene(cams, train_preset)
    get_run_logger().info("reference 3DGS: %d Gaussians, PSNR %.2f", len(result.gaussians), result.psnr_train)
    return result


@task(name="build-pose-index", cache_policy=CACHED, persist_result=True)
def build_pose_index(cams: ReferenceCameras, pose_preset: str):
    get_run_logger().info("building the pose index of %d reference images", len(cams.cameras))
    return steps.build_reference_pose_index(cams, pose_preset)


@task(name="commit-reference", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=1,
      retry_condition_fn=not_user_error)
def commit_reference(site, train, index, cams: ReferenceCameras, flow_run_id: str | None, cfg_hash: str,
                     timings: dict[str, float] | None = None) -> str:
    snapshot = steps.commit_reference(site, train, index, cams, flow_run_id, cfg_hash, timings)
    get_run_logger().info("site %s: reference committed as %s (tag round-000)", site.id, snapshot)
    return snapshot


@task(name="detect-online", cache_policy=CACHED_ACROSS_RUNS, persist_result=True)
def detect_online(site, round: int, snapshot: str, source: FrameSource, config: RoundConfig,
                  flow_run_id: str | None = None) -> OnlineOutcome:
    """The online stage of a round: ONE long-running task over all frames as they arrive."""
    logger = get_run_logger()
    logger.info("round %d: online detection on %s%s", round, source.folder, " (watching)" if source.watch else "")
    ui_progress = round_progress(site.id, round, source)

    def progress(n: int, res: Any) -> None:
        logger.info("round %d: frame %d %s: %s", round, n, res.name, res.status)
        ui_progress(n)

    out = steps.detect_round(site, round, snapshot, source, config, flow_run_id, progress)
    logger.info("round %d: %d frames, %d localised, %.1f s", round, out.frames, out.localised, out.seconds)
    return out


@task(name="post-refine", cache_policy=AFTER_DETECTION, persist_result=True)
def refine(site, snapshot: str, outcome: OnlineOutcome, config: RoundConfig):
    get_run_logger().info("round %d: post-refinement of %d frames", outcome.round, len(outcome.names))
    return steps.refine_round(site, snapshot, outcome, config)


@task(name="update-scene", cache_policy=CACHED, persist_result=True, retries=1, retry_delay_seconds=1,
      retry_condition_fn=not_user_error)
def update_scene(site, round: int, snapshot: str, refined, source: FrameSource, config: str | dict = "cpu"):
    """The change-guided scene update of the round's reference (computes; the commit writes it)."""
    logger = get_run_logger()
    logger.info("round %d: change-guided scene update (preset %s)", round, config)
    upd = steps.update_round(site, round, snapshot, refined, source, config)
    logger.info("round %d: scene update: %d removed, %d added, %d colour-adapted; %d Gaussians; %.1f s", round,
                upd.removed, upd.added, upd.adapted, len(upd.gaussians), upd.seconds.get("total", 0.0))
    return upd


@task(name="commit-round", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=1,
      retry_condition_fn=not_user_error)
def commit_round(site, round: int, outcome: OnlineOutcome, refined, source: FrameSource,
                 flow_run_id: str | None, cfg_hash: str, timings: dict | None = None, update=None) -> dict:
    metrics = steps.commit_round(site, round, outcome, refined, source, flow_run_id, cfg_hash, timings, update)
    get_run_logger().info("site %s: round %d committed and tagged (F1 %s)", site.id, round,
                          f"{metrics['f1']:.3f}" if "f1" in metrics else "n/a")
    return metrics


__all__ = ["CACHED", "FrameSource", "OnlineOutcome", "RoundConfig", "ReferenceCameras", "SurveyConfig",
           "build_pose_index", "commit_reference", "commit_round", "detect_online", "not_user_error",
           "reconstruct_cameras", "refine", "steps", "train_reference", "update_scene"]
