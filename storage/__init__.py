"""storage: the campaign store (Icechunk/Zarr) of oscd — sites, rounds, splat snapshots,
masks, poses, metrics, and history queries (ARCHITECTURE.md, "Storage").

No Prefect and no training in here: flows call `CampaignStore` / `SiteStore` and write
each stage inside `SiteStore.stage(...)`; see storage/design.md for the contract.
"""

from .lock import SiteLock
from .queries import (ChangedRegion, CommitInfo, FrameChange, RoundDiff, RoundInfo, RoundSummary,
                      SiteInfo, SiteView, SplatChange, SplatDiff, diff_splats)
from .schema import PRESETS, SplatWriteStats, StoreSettings, round_tag
from .store import CampaignStore, RoundWriter, SiteStore, Stage

__all__ = [
    "CampaignStore", "SiteStore", "Stage", "RoundWriter", "SiteView", "SiteLock", "StoreSettings",
    "PRESETS", "SplatWriteStats", "CommitInfo", "SiteInfo", "RoundInfo", "RoundSummary", "RoundDiff",
    "FrameChange", "ChangedRegion", "SplatChange", "SplatDiff", "diff_splats", "round_tag",
]
