"""Online scene change detection (METHOD.md §3, §4, §7): cues, the change
representation with L_SSF, sparse multi-view fusion, the online loop with
post-refinement and offline mode, baselines. Entry points: `detect_online`,
`OnlineDetector`, `detect_offline`, `frames_from_folder`, `ChangeConfig.preset`.
"""

from .config import BaselineConfig, ChangeConfig, CueConfig, FusionConfig
from .cues import ChangeCues, compute_cues, get_dense_features
from .online import (FrameResult, OnlineDetector, UnreadableFrame, detect_offline, detect_online,
                     frames_from_folder, refine, replay_online)
from .representation import ChangeState, ChangeView, ssf_loss
from .scene import SceneLayout, inference_camera

__all__ = ["BaselineConfig", "ChangeConfig", "ChangeCues", "ChangeState", "ChangeView", "CueConfig", "FrameResult",
           "FusionConfig", "OnlineDetector", "SceneLayout", "UnreadableFrame", "compute_cues", "detect_offline",
           "detect_online", "frames_from_folder", "get_dense_features", "inference_camera", "refine", "replay_online",
           "ssf_loss"]
