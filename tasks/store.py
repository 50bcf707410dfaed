"""The campaign store as the stages use it: open a site, the one-flow-per-site lock, the
site's camera and the snapshot a round starts from (storage/design.md)."""

from __future__ import annotations

from pathlib import Path

from oscd_core.camera import Camera
from oscd_core.errors import StoreError
from storage import CampaignStore, SiteLock, round_tag

SURVEY_STAGE = "survey"
DETECT_STAGE = "detect"
REFINE_STAGE = "refine"
UPDATE_STAGE = "update"


def open_store(root: str | Path):
    return CampaignStore(root)


def open_site(root: str | Path, site_id: str, create: bool = False, name: str | None = None):
    store = open_store(root)
    if create:
        return store.open_or_create_site(site_id, name=name)
    return store.site(site_id)


def flow_lock(site, owner: str | None = None):
    """The lock that admits one flow per site (next to the store's writer lock)."""
    return SiteLock(site.campaign.lock_dir / f"{site.id}.flow.lock", site.id, owner=owner)


def check_site_free(site) -> None:
    """StoreError now when a flow or another writer holds the site."""
    with flow_lock(site, "check"), site.writing(owner="check"):
        pass


def site_camera(site) -> Camera:
    """The intrinsics of the site's camera (identity pose) as recorded by the survey."""
    cams = site.view().cameras()
    if not cams:
        raise StoreError(f"site {site.id!r} has no camera model yet; run the reference survey first "
                         "(oscd site create)")
    return cams.get("default") or next(iter(cams.values()))


def reference_snapshot(site, round: int) -> str:
    """The snapshot a round starts from: the site as tagged after round-1."""
    done = site.completed_rounds()
    if 0 not in done:
        raise StoreError(f"site {site.id!r} has no reference scene; run the reference survey first "
                         "(oscd site create)")
    if round - 1 not in done:
        raise StoreError(f"site {site.id!r}: round {round} needs round {round - 1} to be complete "
                         f"(completed: {done})")
    return site.repo.lookup_tag(round_tag(round - 1))


def next_round(site) -> int:
    return max(site.completed_rounds(), default=0) + 1
