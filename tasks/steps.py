"""The stages of a campaign as plain functions (oscd_core algorithms + the campaign store),
usable from a notebook without Prefect (ARCHITECTURE.md, "Orchestration"). One module per
concern: `settings`, `inputs`, `store`, `survey`, `rounds`; this module is their index,
which `tasks/__init__.py` wraps as Prefect tasks and `flows/` orders.
"""

from .inputs import check_image_folder
from .rounds import (OnlineOutcome, commit_round, detect_round, iter_frames, load_reference, refine_round,
                     score_round)
from .settings import (STOP_MARKER, FrameSource, RoundConfig, SurveyConfig, change_config, config_hash,
                       round_config_hash)
from .store import (DETECT_STAGE, REFINE_STAGE, SURVEY_STAGE, UPDATE_STAGE, check_site_free, flow_lock,
                    next_round, open_site, open_store, reference_snapshot, site_camera)
from .survey import (ReferenceCameras, build_reference_pose_index, commit_reference, reconstruct_cameras,
                     train_reference_scene)
from .update import NEXT_ID_ATTR, RoundUpdate, heldout_indices, update_config, update_round

__all__ = ["DETECT_STAGE", "NEXT_ID_ATTR", "REFINE_STAGE", "RoundUpdate", "UPDATE_STAGE", "heldout_indices",
           "update_config", "update_round", "STOP_MARKER", "SURVEY_STAGE", "FrameSource", "OnlineOutcome",
           "ReferenceCameras", "RoundConfig", "SurveyConfig", "build_reference_pose_index", "change_config",
           "check_image_folder", "check_site_free", "commit_reference", "commit_round", "config_hash",
           "detect_round", "flow_lock", "iter_frames", "load_reference", "next_round", "open_site", "open_store",
           "reconstruct_cameras", "reference_snapshot", "refine_round", "round_config_hash", "score_round",
           "site_camera", "train_reference_scene"]
