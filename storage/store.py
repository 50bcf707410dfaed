"""The campaign store: one Icechunk repository per site, written in per-stage transactions.

`CampaignStore` is a folder (or object-store URL) of sites; `SiteStore` is one site.
Every completed stage of a flow is one commit carrying its metadata (stage, round,
flow-run id, config hash); a round's last stage tags `round-NNN`. A stage that fails,
or a process killed mid-write, leaves the branch at its last commit: nothing it wrote
is visible. `RoundWriter` commits the online detector's frames and masks in batches
while a round runs. One writer per site at a time (`storage.lock.SiteLock`).
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import icechunk
import numpy as np
import zarr

from oscd_core.errors import InputError, StoreError

from . import _compat, schema, urls
from .lock import SiteLock
from .queries import CommitInfo, RoundDiff, RoundInfo, RoundSummary, SiteInfo, SiteView
from .schema import SplatWriteStats, StoreSettings, round_key, round_tag

log = logging.getLogger(__name__)

BRANCH = "main"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------------------------------
# Campaign: a folder of sites
# ---------------------------------------------------------------------------------------
class CampaignStore:
    """All sites of an inspection campaign under one root: a local folder, or an object
    store as s3://bucket/prefix (AWS S3, MinIO, any S3-compatible server) or gs://bucket/prefix.

    storage_options go to icechunk's s3_storage / gcs_storage (endpoint_url, region,
    access_key_id, ...); without them the environment gives them (AWS_ENDPOINT_URL_S3,
    AWS_ACCESS_KEY_ID, ..., OSCD_STORAGE_OPTIONS; `urls.resolve_options`), which is how
    flows, whose store parameter is a URL only, reach an object store.
    lock_dir: where site locks live; defaults to `<urls.local_state_dir(root)>/.locks`: the
    root itself for a local folder, $XDG_CACHE_HOME/oscd/remote/<hash of the URL> (~/.cache/…)
    for an object store, where the lock then guards one host only."""

    def __init__(self, root: str | Path, storage_options: Mapping[str, Any] | None = None,
                 settings: StoreSettings | None = None, lock_dir: str | Path | None = None):
        self.root = str(root).rstrip("/") or "/"
        self.local = urls.is_local(self.root)
        self.storage_options = dict(storage_options or {})
        self.settings = settings or StoreSettings()
        self.lock_dir = Path(lock_dir) if lock_dir is not None else urls.local_state_dir(self.root) / ".locks"
        _compat.quiet_icechunk_logs()

    def __repr__(self) -> str:
        return f"CampaignStore({self.root!r})"

    def _site_url(self, site_id: str) -> str:
        return f"{self.root}/{site_id}"

    def _storage(self, site_id: str) -> icechunk.Storage:
        return urls.storage_for(self._site_url(site_id), self.storage_options)

    def site_exists(self, site_id: str) -> bool:
        schema.check_name("site", site_id)
        if self.local and not Path(urls.local_path(self._site_url(site_id))).is_dir():
            return False
        try:
            return icechunk.Repository.exists(self._storage(site_id))
        except icechunk.IcechunkError as exc:
            reason = (str(exc).strip().splitlines() or ["?"])[0].lstrip("x ")   # icechunk adds a trace
            raise StoreError(f"cannot read site {site_id!r} in {self.root}: {reason}; check the URL, the "
                             "endpoint and the credentials (storage/design.md, \"Object stores\")") from None

    def list_sites(self) -> list[str]:
        """Ids of the sites in this campaign, sorted. On s3:// one LIST request (boto3,
        `oscd[s3]`) plus one existence check per candidate; not supported on gs://."""
        if self.local:
            root = Path(urls.local_path(self.root))
            names = [p.name for p in root.iterdir() if p.is_dir()] if root.is_dir() else []
        else:
            names = urls.object_children(self.root, self.storage_options)
        return sorted(n for n in names if schema._NAME_RE.match(n) and self.site_exists(n))

    def create_site(self, site_id: str, name: str | None = None, cameras: Mapping | None = None,
                    attrs: Mapping | None = None, flow_run_id: str | None = None) -> "SiteStore":
        """Create the repository of a new site and commit its attrs."""
        schema.check_name("site", site_id)
        lock = SiteLock(self.lock_dir / f"{site_id}.lock", site_id, owner=flow_run_id)
        with lock:
            if self.site_exists(site_id):
                raise StoreError(f"site {site_id!r} already exists in {self.root}; choose another name "
                                 "or run rounds on the existing site")
            if self.local:
                Path(urls.local_path(self.root)).mkdir(parents=True, exist_ok=True)
            try:
                repo = _compat.create_repository(self._storage(site_id))
            except icechunk.IcechunkError as exc:
                raise StoreError(f"cannot create site {site_id!r} in {self.root}: {exc}") from exc
            site = SiteStore(self, site_id, repo, lock=lock)
            with site.stage("create", round=None, flow_run_id=flow_run_id) as tx:
                tx.root.attrs.update({"oscd_schema": schema.SCHEMA_VERSION})
                tx.set_site(name=name or site_id, cameras=cameras, created=_now(), **dict(attrs or {}))
        log.info("created site %s in %s", site_id, self.root)
        return site

    def site(self, site_id: str) -> "SiteStore":
        """Open an existing site."""
        if not self.site_exists(site_id):
            try:
                known = self.list_sites()
            except StoreError:   # an object store that cannot be listed
                known = []
            hint = f"known sites: {', '.join(known)}" if known else "this campaign has no sites yet"
            raise StoreError(f"unknown site {site_id!r} in {self.root} ({hint}); create it first "
                             "(oscd site create)")
        try:
            repo = icechunk.Repository.open(self._storage(site_id))
        except icechunk.IcechunkError as exc:
            raise StoreError(f"cannot open site {site_id!r} in {self.root}: {exc}") from exc
        return SiteStore(self, site_id, repo)

    def open_or_create_site(self, site_id: str, **kwargs) -> "SiteStore":
        return self.site(site_id) if self.site_exists(site_id) else self.create_site(site_id, **kwargs)


# ---------------------------------------------------------------------------------------
# One site
# ---------------------------------------------------------------------------------------
class SiteStore:
    """One site's repository: reading (views, history) and writing (stages, rounds)."""

    def __init__(self, campaign: CampaignStore, site_id: str, repo: icechunk.Repository,
                 lock: SiteLock | None = None):
        self.campaign = campaign
        self.id = site_id
        self.repo = repo
        self.settings = campaign.settings
        self._lock = lock or SiteLock(campaign.lock_dir / f"{site_id}.lock", site_id)

    def __repr__(self) -> str:
        return f"SiteStore({self.id!r} in {self.campaign.root!r})"

    def __reduce__(self):
        # Pickles as "reopen this site" (no lock, no open sessions), e.g. for task inputs.
        c = self.campaign
        return (_reopen_site, (c.root, c.storage_options, c.settings.model_dump(), str(c.lock_dir), self.id))

    # -- locking ------------------------------------------------------------------------
    @contextmanager
    def writing(self, owner: str | None = None) -> Iterator["SiteStore"]:
        """Hold the site's writer lock for a whole flow (re-entrant); StoreError if taken."""
        self._lock.acquire(owner)
        try:
            yield self
        finally:
            self._lock.release()

    def lock_holder(self) -> dict | None:
        return self._lock.holder()

    # -- reading ------------------------------------------------------------------------
    def head(self) -> str:
        """Snapshot id of the branch tip."""
        return self.repo.lookup_branch(BRANCH)

    def view(self, round: int | None = None, snapshot: str | None = None) -> SiteView:
        """A read-only view: the tip, the site as of round k (its tag), or a snapshot."""
        if round is not None and snapshot is not None:
            raise InputError("give either round or snapshot, not both")
        if round is not None:
            tag = round_tag(round)
            try:
                snapshot = self.repo.lookup_tag(tag)
            except icechunk.IcechunkError:
                done = sorted(self.completed_rounds())
                raise StoreError(f"site {self.id!r} has no completed round {round} (tag {tag}); "
                                 f"completed rounds: {done or 'none'}") from None
        else:
            snapshot = snapshot or self.head()
        try:
            session = self.repo.readonly_session(snapshot_id=snapshot)
        except icechunk.IcechunkError as exc:
            raise StoreError(f"site {self.id!r} has no snapshot {snapshot!r}: {exc}") from exc
        root = zarr.open_group(store=session.store, mode="r")
        return SiteView(self, root, snapshot)

    def at(self, round: int) -> SiteView:
        """The site as it was when round k completed (round 0: after the reference survey)."""
        return self.view(round=round)

    def completed_rounds(self) -> list[int]:
        out = []
        for tag in self.repo.list_tags():
            if tag.startswith("round-") and tag[6:].isdigit():
                out.append(int(tag[6:]))
        return sorted(out)

    def history(self) -> list[CommitInfo]:
        """Every commit of the site, newest first, with its stage metadata and tags."""
        tags: dict[str, list[str]] = {}
        for tag in self.repo.list_tags():
            tags.setdefault(self.repo.lookup_tag(tag), []).append(tag)
        return [CommitInfo.from_snapshot(info, sorted(tags.get(info.id, [])))
                for info in self.repo.ancestry(branch=BRANCH)]

    def info(self) -> SiteInfo:
        return self.view().info()

    def rounds(self) -> list[RoundInfo]:
        return self.view().rounds()

    def round_summary(self, k: int) -> RoundSummary:
        return self.view().round_summary(k)

    def diff_rounds(self, a: int, b: int) -> RoundDiff:
        return self.view().diff_rounds(a, b)

    def masks(self, k: int, frame: int | str, kind: str = "online"):
        return self.view().masks(k, frame, kind)

    def reference_splat(self, round: int | None = None, as_numpy: bool = False):
        """The reference splat now, or as it was after round k."""
        return self.view(round=round).reference_splat(as_numpy=as_numpy)

    def pose_index(self, round: int | None = None):
        return self.view(round=round).pose_index()

    # -- writing ------------------------------------------------------------------------
    @contextmanager
    def stage(self, stage: str, round: int | None, flow_run_id: str | None = None,
              config_hash: str | None = None, complete_round: bool = False,
              message: str | None = None, metadata: Mapping[str, Any] | None = None) -> Iterator["Stage"]:
        """One transaction: commits on success, discards everything on an exception.

        complete_round=True marks the round complete in the same commit and tags it
        `round-NNN` (round 0 = the reference survey)."""
        schema.check_name("stage", stage)
        if round is not None and (not isinstance(round, int) or round < 0):
            raise InputError(f"round must be a non-negative integer, got {round!r}")
        if complete_round and round is None:
            raise InputError("complete_round needs a round number")
        tag = round_tag(round) if complete_round else None
        with self.writing():
            if tag and tag in self.repo.list_tags():
                raise StoreError(f"round {round} of site {self.id!r} is already complete (tag {tag}); "
                                 f"run round {max(self.completed_rounds()) + 1} instead")
            session = self.repo.writable_session(BRANCH)
            tx = Stage(self, session, stage, round)
            try:
                yield tx
                if complete_round:
                    tx._mark_complete()
                elif round and not (metadata or {}).get("partial") and tx._has_round():
                    tx._mark_stage_done(stage)
                meta = {"stage": stage, "round": round, "flow_run_id": flow_run_id,
                        "config_hash": config_hash, "site": self.id, **dict(metadata or {})}
                meta = schema.jsonable(meta, "commit metadata")
                tx.root.attrs.update({"last_commit": {**meta, "time": _now()}})
                text = message or (f"{stage}" + (f" (round {round})" if round is not None else ""))
                try:
                    tx.snapshot_id = _compat.commit(session, text, meta)
                except _compat.ConflictError as exc:
                    raise StoreError(f"site {self.id!r} was changed by another writer during stage "
                                     f"{stage!r}; re-run the stage") from exc
            except BaseException:
                tx._closed = True
                if session.has_uncommitted_changes:
                    session.discard_changes()
                log.info("site %s: stage %s (round %s) failed, nothing committed", self.id, stage, round)
                raise
            tx._closed = True
            if tag:
                self.repo.create_tag(tag, tx.snapshot_id)
            log.info("site %s: committed stage %s (round %s) as %s%s", self.id, stage, round,
                     tx.snapshot_id, f", tagged {tag}" if tag else "")

    def round_writer(self, round: int, image_size: tuple[int, int], flow_run_id: str | None = None,
                     config_hash: str | None = None, batch_frames: int | None = None,
                     stage: str = "detect", resume: bool = False) -> "RoundWriter":
        """A writer for the online stage of a round: frames arrive, batches are committed."""
        return RoundWriter(self, round, image_size, flow_run_id, config_hash,
                           batch_frames or self.settings.batch_frames, stage, resume)

    def complete_round(self, round: int, flow_run_id: str | None = None, config_hash: str | None = None,
                       metrics: Mapping | None = None, timings: Mapping | None = None) -> str:
        """Commit the end of a round (optional metrics/timings) and tag it `round-NNN`."""
        with self.stage("complete", round, flow_run_id, config_hash, complete_round=True) as tx:
            if round > 0:
                tx._round_group()
            if metrics:
                tx.set_metrics(metrics)
            if timings:
                tx.set_timings(timings)
        return tx.snapshot_id

    def collect_garbage(self, older_than: _dt.timedelta = _dt.timedelta(hours=1)) -> dict:
        """Delete chunks no commit references (left by failed or killed writers)."""
        with self.writing():
            cutoff = _dt.datetime.now(_dt.timezone.utc) - older_than
            summary = self.repo.garbage_collect(cutoff)
        return {k: getattr(summary, k) for k in dir(summary) if not k.startswith("_")
                and isinstance(getattr(summary, k), int)}

    def disk_bytes(self) -> int:
        """Bytes stored for this site: files on disk, or objects under its prefix on s3://
        (boto3, `oscd[s3]`); orphaned chunks of killed writers count until collected."""
        if not self.campaign.local:
            return urls.object_bytes(self.campaign._site_url(self.id), self.campaign.storage_options)
        total = 0
        for dirpath, _, files in os.walk(urls.local_path(self.campaign._site_url(self.id))):
            for f in files:
                total += os.path.getsize(os.path.join(dirpath, f))
        return total


# ---------------------------------------------------------------------------------------
# A stage transaction
# ---------------------------------------------------------------------------------------
class Stage:
    """What a stage writes, inside one uncommitted Icechunk session.

    `root` is the writable zarr root group; the methods below keep the schema."""

    def __init__(self, site: SiteStore, session: icechunk.Session, stage: str, round: int | None):
        self.site = site
        self.session = session
        self.stage = stage
        self.round = round
        self.snapshot_id: str | None = None
        self._closed = False
        self.root = zarr.open_group(store=session.store, mode="a")

    def _check_open(self) -> None:
        if self._closed:
            raise StoreError(f"stage {self.stage!r} is already committed or discarded")

    # -- site ---------------------------------------------------------------------------
    def set_site(self, name: str | None = None, cameras: Mapping | None = None, **attrs) -> None:
        """Update the site attrs (name, camera models: name → Camera or its dict)."""
        self._check_open()
        site = dict(self.root.attrs.get("site", {"id": self.site.id}))
        if name is not None:
            site["name"] = name
        if cameras is not None:
            site["cameras"] = {str(k): (v.to_dict() if hasattr(v, "to_dict") else dict(v))
                               for k, v in cameras.items()}
        site.update(attrs)
        self.root.attrs.update({"site": schema.jsonable(site, "site attribute")})

    # -- reference ----------------------------------------------------------------------
    def write_reference(self, gaussians=None, pose_index: Mapping | None = None,
                        pose_index_attrs: Mapping | None = None, relayout: bool = False) -> SplatWriteStats | None:
        """Write the reference splat and/or the pose index."""
        stats = self.write_splat(gaussians, relayout=relayout) if gaussians is not None else None
        if pose_index is not None:
            self.write_pose_index(pose_index, pose_index_attrs)
        return stats

    def write_splat(self, gaussians, relayout: bool = False) -> SplatWriteStats:
        """Make `gaussians` the current reference splat, rewriting only changed chunks.

        In a round (round > 0) this is the scene update: the round's `splat` group
        records what changed."""
        self._check_open()
        group = self.root.require_group("reference").require_group("splat")
        stats = schema.write_splat(group, gaussians, self.site.settings, relayout)
        if self.round:
            g = self._round_group()
            sg = g.require_group("splat")
            sg.attrs.update({**stats.as_dict(), "stage": self.stage})
        log.info("site %s: splat of %d Gaussians (+%d −%d ~%d), %d/%d chunks written", self.site.id,
                 stats.n_gaussians, stats.added, stats.removed, stats.modified, stats.chunks_written,
                 stats.chunks_total)
        return stats

    def write_pose_index(self, arrays: Mapping, attrs: Mapping | None = None) -> None:
        self._check_open()
        schema.write_pose_index(self.root.require_group("reference"), arrays, attrs)

    # -- rounds -------------------------------------------------------------------------
    def _round_group(self) -> zarr.Group:
        if not self.round:
            raise InputError(f"stage {self.stage!r} has no round (round must be ≥ 1 for round data)")
        rounds = self.root.require_group("rounds")
        key = round_key(self.round)
        if key not in rounds:
            raise StoreError(f"round {self.round} of site {self.site.id!r} was not started; "
                             "begin it first (begin_round or a RoundWriter)")
        return rounds[key]

    def _has_round(self) -> bool:
        return bool(self.round) and "rounds" in self.root and round_key(self.round) in self.root["rounds"]

    def begin_round(self, image_size: tuple[int, int], restart: bool = False, **attrs) -> zarr.Group:
        """Create round `round` for frames of image_size (H, W), or reuse a started one.

        restart=True empties a started (incomplete) round first."""
        self._check_open()
        k = self.round
        if not k:
            raise InputError("begin_round needs a round ≥ 1 (round 0 is the reference survey)")
        if "reference" not in self.root or "splat" not in self.root["reference"]:
            raise StoreError(f"site {self.site.id!r} has no reference scene; run the reference survey first")
        done = self.site.completed_rounds()
        if k in done:
            raise StoreError(f"round {k} of site {self.site.id!r} is already complete (tag {round_tag(k)}); "
                             f"run round {max(done) + 1} instead")
        last = max([d for d in done if d > 0], default=0)
        if k != last + 1:
            raise StoreError(f"cannot start round {k} of site {self.site.id!r}: the next round is {last + 1}")
        rounds = self.root.require_group("rounds")
        key = round_key(k)
        if key in rounds and not restart:
            g = rounds[key]
            if list(g.attrs["image_size"]) != [int(v) for v in image_size]:
                raise InputError(f"round {k} holds frames of size {tuple(g.attrs['image_size'])}, got "
                                 f"{tuple(image_size)}; pass restart=True to start the round again")
            return g
        return schema.create_round(rounds, k, image_size, self.site.settings,
                                   {"started": _now(), **schema.jsonable(attrs)})

    def append_frames(self, names: Sequence[str], cameras: Sequence | None = None,
                      localised: Sequence[bool] | None = None, masks=None, cues=None) -> tuple[int, int]:
        """Append frames (names, Camera or None, online masks B×H×W, cues); returns (start, end)."""
        self._check_open()
        return schema.append_frames(self._round_group(), names, cameras, localised, masks, cues)

    def write_masks(self, kind: str, masks, start: int = 0) -> None:
        """Write masks ("online" or "refined") of frames start.. (F×H×W bool)."""
        self._check_open()
        schema.write_masks(self._round_group(), kind, masks, start)

    def write_cues(self, cues, start: int = 0) -> None:
        self._check_open()
        schema.write_cues(self._round_group(), cues, start)

    def set_metrics(self, metrics: Mapping) -> None:
        self._update_round_attr("metrics", metrics)

    def set_timings(self, timings: Mapping) -> None:
        self._update_round_attr("timings", timings)

    def _update_round_attr(self, key: str, values: Mapping) -> None:
        self._check_open()
        g = self._round_group()
        merged = {**dict(g.attrs.get(key, {})), **schema.jsonable(dict(values), key)}
        g.attrs.update({key: merged})

    def _mark_stage_done(self, stage: str) -> None:
        g = self._round_group()
        stages = list(g.attrs.get("stages", []))
        if stage not in stages:
            g.attrs.update({"stages": stages + [stage]})

    def _mark_complete(self) -> None:
        if self.round:
            g = self._round_group()
            g.attrs.update({"status": "complete", "completed": _now()})
            self._mark_stage_done(self.stage)


# ---------------------------------------------------------------------------------------
# The online stage: frames and masks committed in batches
# ---------------------------------------------------------------------------------------
class RoundWriter:
    """Append frames as they arrive; every `batch_frames` frames are one commit.

    ```
    with site.round_writer(3, (H, W), flow_run_id=fr, config_hash=h) as w:
        for frame in stream:
            w.add(frame.name, camera_or_None, mask, cue=None)
    ```
    A clean exit commits the rest and marks the stage done; an exception drops the
    frames not yet committed (the repository stays at the last batch). resume=False
    (default) restarts a round whose previous online stage failed half-way;
    resume=True keeps its committed frames (see `committed_names`)."""

    def __init__(self, site: SiteStore, round: int, image_size: tuple[int, int], flow_run_id: str | None,
                 config_hash: str | None, batch_frames: int, stage: str = "detect", resume: bool = False):
        if not isinstance(round, int) or round < 1:
            raise InputError(f"a RoundWriter needs a round ≥ 1, got {round!r}")
        self.site, self.round, self.stage = site, round, stage
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.flow_run_id, self.config_hash = flow_run_id, config_hash
        self.batch_frames = int(batch_frames)
        self.resume = resume
        self._buffer: list[tuple] = []
        self._batches = 0
        self._started = False
        self._closed = False
        self.committed_names: list[str] = []
        self.snapshot_id: str | None = None

    @property
    def frames_committed(self) -> int:
        return len(self.committed_names)

    def __enter__(self) -> "RoundWriter":
        self.site._lock.acquire(self.flow_run_id)
        try:
            self._begin()
        except BaseException:
            self.site._lock.release()
            raise
        return self

    def _begin(self) -> None:
        with self.site.stage(self.stage, self.round, self.flow_run_id, self.config_hash,
                             message=f"{self.stage} (round {self.round}): start",
                             metadata={"batch": 0, "partial": True}) as tx:
            g = tx.begin_round(self.image_size, restart=not self.resume)
            g.attrs.update({"status": "running"})
            self.committed_names = g["frames/names"][:].tolist()
        self._started = True

    def add(self, name: str, camera=None, mask=None, cue=None, localised: bool | None = None) -> None:
        """Queue one frame's online result (camera None = not localised, mask H×W bool)."""
        if self._closed:
            raise StoreError("this RoundWriter is closed")
        if mask is not None:
            mask = schema._check_masks_shape(mask, self.image_size, name)
        self._buffer.append((str(name), camera, mask, cue,
                             (camera is not None) if localised is None else bool(localised)))
        if len(self._buffer) >= self.batch_frames:
            self.flush()

    def flush(self) -> str | None:
        """Commit the queued frames as one batch; returns the snapshot id."""
        if not self._buffer:
            return None
        batch, self._buffer = self._buffer, []
        self._batches += 1
        names = [b[0] for b in batch]
        h, w = self.image_size
        masks = [b[2] if b[2] is not None else _zeros((h, w)) for b in batch]
        cues = [b[3] for b in batch]
        with self.site.stage(self.stage, self.round, self.flow_run_id, self.config_hash,
                             message=f"{self.stage} (round {self.round}): frames "
                                     f"{self.frames_committed}..{self.frames_committed + len(batch) - 1}",
                             metadata={"batch": self._batches, "partial": True,
                                       "frames": [self.frames_committed, self.frames_committed + len(batch)]}) as tx:
            start, _ = tx.append_frames(names, [b[1] for b in batch], [b[4] for b in batch], _stack(masks))
            if any(c is not None for c in cues):
                ref = next(c for c in cues if c is not None)
                filled = [np.zeros_like(np.asarray(ref, np.float16)) if c is None else c for c in cues]
                tx.write_cues(np.stack(filled), start)
        self.committed_names.extend(names)
        self.snapshot_id = tx.snapshot_id
        return tx.snapshot_id

    def close(self, metrics: Mapping | None = None, timings: Mapping | None = None) -> str:
        """Commit the remaining frames and mark the online stage done."""
        if self._closed:
            return self.snapshot_id
        self.flush()
        with self.site.stage(self.stage, self.round, self.flow_run_id, self.config_hash,
                             message=f"{self.stage} (round {self.round}): done, {self.frames_committed} frames",
                             metadata={"batch": self._batches, "partial": False,
                                       "frames": self.frames_committed}) as tx:
            if metrics:
                tx.set_metrics(metrics)
            if timings:
                tx.set_timings(timings)
            tx._mark_stage_done(self.stage)
        self._closed = True
        self.snapshot_id = tx.snapshot_id
        return tx.snapshot_id

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self.close()
            else:
                dropped = len(self._buffer)
                self._buffer = []
                self._closed = True
                log.info("site %s round %d: %s failed; %d queued frames dropped, %d committed",
                         self.site.id, self.round, self.stage, dropped, self.frames_committed)
        finally:
            self.site._lock.release()


def _reopen_site(root, storage_options, settings, lock_dir, site_id) -> SiteStore:
    return CampaignStore(root, storage_options, StoreSettings(**settings), lock_dir).site(site_id)


def _zeros(shape):
    return np.zeros(shape, bool)


def _stack(arrays):
    return np.stack([np.asarray(a, bool) for a in arrays])
