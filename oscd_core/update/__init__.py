"""Change-guided scene update R_ref → R_inf (METHOD.md §5; issue 11). See design.md.

Entry: `update_scene(reference, frames, masks, config)`; settings `UpdateConfig`
with presets `cpu`, `gpu`, `paper` (the official code's rules).
"""

from .config import UPDATE_PRESETS, UpdateConfig
from .scene_update import UpdateResult, update_scene

__all__ = ["UPDATE_PRESETS", "UpdateConfig", "UpdateResult", "update_scene"]
