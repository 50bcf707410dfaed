"""Campaign operations on Prefect (issue 15): one round per site across hosts (a global
concurrency limit per site), what a round leaves in the Prefect UI (table, link and progress
artifacts, the `oscd.round.completed` event), listing flow runs and retrying a failed run in
place.

The flows call `site_slot` and `publish_round`; the online stage feeds a progress artifact
(`tasks.artifacts.round_progress`).
Each is best effort where Prefect cannot help (no flow-run context, an API without the
feature): it logs one note and the round goes on; the file locks of `tasks.steps` still
admit one flow per site on one host.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from oscd_core.errors import InputError, StoreError
from tasks.artifacts import artifact_key

log = logging.getLogger(__name__)

ROUND_EVENT = "oscd.round.completed"
#: oscd's loggers, shown in the flow-run logs (PREFECT_LOGGING_EXTRA_LOGGERS)
OSCD_LOGGERS = "oscd_core,storage,tasks,flows"
#: seconds a flow waits for its site's concurrency slot; unset: as long as it takes
SLOT_TIMEOUT_ENV = "OSCD_SITE_SLOT_TIMEOUT"
#: the shortest lease Prefect's API grants (s); a shorter `lease_s` still sets the heartbeat
MIN_LEASE_S = 60.0


def site_limit_name(site_id: str) -> str:
    """The Prefect global concurrency limit of a site: `oscd-site-<id>`, limit 1."""
    return f"oscd-site-{site_id}"


def show_oscd_logs(level: str | None = None) -> None:
    """oscd's loggers at INFO (or $OSCD_LOG_LEVEL) unless set, so that with
    PREFECT_LOGGING_EXTRA_LOGGERS (set by the CLI) their records reach the flow-run logs
    (Prefect's root logger is at WARNING in a flow-run process)."""
    for name in OSCD_LOGGERS.split(","):
        lg = logging.getLogger(name)
        if lg.level == logging.NOTSET:
            lg.setLevel(level or os.environ.get("OSCD_LOG_LEVEL", "INFO").upper())


show_oscd_logs()


def _in_flow_run() -> bool:
    from prefect.context import FlowRunContext

    return FlowRunContext.get() is not None


# ---------------------------------------------------------------------------------------
# one round per site: a global concurrency limit
# ---------------------------------------------------------------------------------------
@contextmanager
def site_slot(site_id: str, timeout: float | None = None, lease_s: float = 120.0):
    """Hold the site's slot of its global concurrency limit (created on first use, limit 1)
    for the whole flow: a second flow of the same site, on any host served by the same
    Prefect API, waits here (or, after `timeout` s — default $OSCD_SITE_SLOT_TIMEOUT —
    fails with one StoreError). The slot is a lease renewed every `lease_s`/3 s: a killed
    holder's lease expires after `lease_s`, and a Prefect server running its services
    (`oscd server`) then revokes it. Prefect's zero-setup ephemeral server runs no such
    service and forgets its leases when its process ends, so there a killed holder's slot
    would stay taken for good: the holder also keeps a heartbeat record in PREFECT_HOME
    (`SlotRecord`), and a waiter that finds the recorded process gone (or, from another
    host, the record older than `lease_s`; or no record after waiting `lease_s`) frees the
    slot (one warning) and takes it. Outside a flow run, or when
    the API refuses global concurrency limits, a no-op with a logged note (the site's file
    locks still hold).

    (Prefect's `concurrency()` context manager leaves a timed-out acquisition queued in
    its per-limit service, which then blocks the next one in the same process; hence this
    loop on the client's lease endpoints.)"""
    if timeout is None and os.environ.get(SLOT_TIMEOUT_ENV):
        timeout = float(os.environ[SLOT_TIMEOUT_ENV])
    name = site_limit_name(site_id)
    if not _in_flow_run():
        yield None
        return
    import httpx
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        try:
            client.upsert_global_concurrency_limit_by_name(name, 1)
        except Exception as exc:  # noqa: BLE001 - an API without global concurrency limits
            log.info("site %s: no Prefect global concurrency limit (%s); relying on the site's file locks",
                     site_id, exc)
            yield None
            return
        record = SlotRecord(name) if _ephemeral(client) else None
        started = time.monotonic()
        deadline = None if timeout is None else started + timeout
        noted = False
        while True:
            try:
                resp = client.increment_concurrency_slots_with_lease(names=[name], slots=1, mode="concurrency",
                                                                     lease_duration=max(lease_s, MIN_LEASE_S))
                break
            except httpx.HTTPStatusError as exc:
                if exc.response.status_code != 423:
                    raise
            if record is not None and record.reclaim_if_dead(client, lease_s, time.monotonic() - started):
                continue
            if deadline is not None and time.monotonic() >= deadline:
                raise StoreError(f"site {site_id!r} is busy: another flow holds its concurrency slot {name} "
                                 f"(waited {timeout:g} s); one round per site at a time")
            if not noted:
                log.info("site %s: another flow holds %s; waiting for it", site_id, name)
                noted = True
            time.sleep(1.0 if deadline is None else max(0.05, min(1.0, deadline - time.monotonic())))
        lease = resp.json()["lease_id"]
        log.info("site %s: holding the concurrency slot %s", site_id, name)
        if record is not None:
            record.beat(lease)
        stop = threading.Event()

        def renew() -> None:
            with get_client(sync_client=True) as c:
                while not stop.wait(lease_s / 3):
                    try:
                        c.renew_concurrency_lease(lease, lease_duration=max(lease_s, MIN_LEASE_S))
                        if record is not None:
                            record.beat(lease)
                    except Exception as exc:  # noqa: BLE001 - retried at the next period
                        log.warning("site %s: renewing the lease of %s failed (%s)", site_id, name, exc)

        renewer = threading.Thread(target=renew, name=f"oscd-slot-{site_id}", daemon=True)
        renewer.start()
        try:
            yield name
        finally:
            stop.set()
            renewer.join(10)
            client.release_concurrency_slots_with_lease(lease)
            if record is not None:
                record.clear(lease)


def _ephemeral(client) -> bool:
    """True when `client` talks to Prefect's zero-setup ephemeral server (no services)."""
    from prefect.client.base import ServerType

    return getattr(client, "server_type", None) == ServerType.EPHEMERAL


class SlotRecord:
    """The heartbeat of a site slot's holder on an ephemeral Prefect server:
    `$PREFECT_HOME/oscd-slots/<limit>.json` = {lease, pid, host, beat (epoch s)}, rewritten
    at every lease renewal and removed at release. The processes that share an ephemeral
    server's database share its PREFECT_HOME, so they see each other's records."""

    def __init__(self, name: str):
        from prefect.settings import PREFECT_HOME

        self.name = name
        self.path = Path(PREFECT_HOME.value()).expanduser() / "oscd-slots" / f"{name}.json"

    def read(self) -> dict | None:
        try:
            return json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None

    def beat(self, lease) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        tmp.write_text(json.dumps({"lease": str(lease), "pid": os.getpid(), "host": socket.gethostname(),
                                   "beat": time.time()}))
        os.replace(tmp, self.path)

    def clear(self, lease) -> None:
        rec = self.read()
        if rec is not None and rec.get("lease") == str(lease):
            self.path.unlink(missing_ok=True)

    def reclaim_if_dead(self, client, lease_s: float, waited_s: float) -> bool:
        """Free the slot when its holder is gone: the recorded process no longer runs (a
        record of this host, `storage.lock.pid_alive`), the record of another host is older
        than `lease_s`, or there is none and this waiter has waited `lease_s`. Decided and
        done under a file lock, so that of several waiters one frees it. True when freed."""
        import fcntl

        from storage.lock import pid_alive

        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_suffix(".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            rec = self.read()
            if rec is None:
                dead, held = waited_s >= lease_s, "no heartbeat record"
            elif rec.get("host") == socket.gethostname():
                dead = not pid_alive(int(rec.get("pid", -1)))
                held = f"pid {rec.get('pid')} on {rec.get('host')} no longer runs"
            else:
                age = time.time() - float(rec.get("beat", 0.0))
                dead, held = age > lease_s, f"pid {rec.get('pid')} on {rec.get('host')}, last heartbeat {age:.0f} s ago"
            if not dead:
                return False
            client.release_concurrency_slots(names=[self.name], slots=1, occupancy_seconds=float(lease_s))
            # this waiter's own record keeps the others from freeing the slot a second time
            # before the one that acquires it writes its own
            self.beat("reclaimed")
        log.warning("concurrency slot %s: its holder stopped renewing it (%s; the lease is %g s); "
                    "freed it, as Prefect's ephemeral server revokes no expired lease", self.name, held, lease_s)
        return True


# ---------------------------------------------------------------------------------------
# what a round leaves in the UI
# ---------------------------------------------------------------------------------------
def round_record(site, k: int, metrics: dict[str, Any]) -> dict[str, Any]:
    """The row of a round's table artifact and event payload: frames, localised, F1 (when
    GT exists), mean changed fraction of the refined masks, Gaussians added/removed."""
    summary = site.view().round_summary(k)
    fr = [f.refined_fraction if f.refined_fraction is not None else f.online_fraction
          for f in summary.frame_changes]
    fr = [f for f in fr if f is not None]
    sp = summary.splat
    return {"site": site.id, "round": k, "frames": summary.frames, "localised": summary.localised,
            "f1": metrics.get("f1"), "miou": metrics.get("miou"),
            "changed_fraction": sum(fr) / len(fr) if fr else 0.0,
            "gaussians_added": sp.added if sp else 0, "gaussians_removed": sp.removed if sp else 0,
            "gaussians_modified": sp.modified if sp else 0, "snapshot_id": metrics.get("snapshot_id")}


def changed_percent_label(fraction: float) -> str:
    """The whole percent changed, zero-padded to 3 digits ("007"), as a resource label of the
    event: automations match labels by exact value or prefix, so "at least 6 %" is
    ["006", "007", "008", "009", "01*", …, "09*", "100"] (README, "Running a campaign")."""
    return f"{max(0, min(100, int(100 * float(fraction)))):03d}"


def alert_values(percent: int) -> list[str]:
    """The label values of `oscd.changed-percent` that mean "at least `percent` %" (1–100)."""
    vals = [f"{p:03d}" for p in range(percent, min(100, (percent // 10 + 1) * 10))]
    vals += [f"0{d}*" for d in range(percent // 10 + 1, 10)]
    return vals + ["100"]


def publish_round(site, k: int, metrics: dict[str, Any]) -> dict[str, Any] | None:
    """After a round's commit: its table artifact and the `oscd.round.completed` event
    (resource `oscd.site.<id>`, payload = the table row). Best effort: a failure is logged."""
    if not _in_flow_run():
        return None
    try:
        row = round_record(site, k, metrics)
        from prefect.artifacts import create_table_artifact
        from prefect.events import emit_event

        create_table_artifact([row], key=artifact_key(site.id, "round"),
                              description=f"site {site.id} round {k}: frames, F1, changed fraction, Gaussians")
        emit_event(ROUND_EVENT, resource={"prefect.resource.id": f"oscd.site.{site.id}",
                                          "prefect.resource.name": site.id, "oscd.round": str(k),
                                          "oscd.changed-percent": changed_percent_label(row["changed_fraction"])},
                   payload=row)
        log.info("site %s round %d: %.2f %% changed, %d frames (%d localised); event %s emitted", site.id, k,
                 100 * row["changed_fraction"], row["frames"], row["localised"], ROUND_EVENT)
        return row
    except Exception as exc:  # noqa: BLE001 - the round is committed; the UI record is extra
        log.warning("site %s round %d: artifacts/event not recorded (%s)", site.id, k, exc)
        return None


def publish_report_link(site_id: str, page, round: int | None = None) -> bool:
    """A link artifact to a written HTML report page, when a Prefect API is configured."""
    if not os.environ.get("PREFECT_API_URL"):
        return False
    from pathlib import Path

    from prefect.artifacts import create_link_artifact

    try:
        with warnings.catch_warnings():   # outside a run Prefect 3.9 warns that this is deprecated
            warnings.simplefilter("ignore", FutureWarning)
            create_link_artifact(Path(page).resolve().as_uri(), link_text=f"report: site {site_id}"
                                 + (f" round {round}" if round is not None else ""),
                                 key=artifact_key(site_id, "report"), description="oscd HTML report")
        return True
    except Exception as exc:  # noqa: BLE001
        log.info("no report link artifact (%s)", exc)
        return False


# ---------------------------------------------------------------------------------------
# runs and retry in place
# ---------------------------------------------------------------------------------------
def list_runs(site: str | None = None, failed: bool = False, limit: int = 200) -> list[dict[str, Any]]:
    """The campaign flow runs, newest first: id, flow, site, round, state, started, failed stage."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (FlowFilter, FlowFilterName, FlowRunFilter, FlowRunFilterState,
                                                FlowRunFilterStateType)
    from prefect.client.schemas.objects import StateType
    from prefect.client.schemas.sorting import FlowRunSort

    from flows.campaign import FLOWS

    run_filter = FlowRunFilter(state=FlowRunFilterState(type=FlowRunFilterStateType(
        any_=[StateType.FAILED, StateType.CRASHED]))) if failed else None
    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=list(FLOWS))),
                                     flow_run_filter=run_filter, sort=FlowRunSort.START_TIME_DESC, limit=limit)
        runs = [r for r in runs if site is None or r.parameters.get("site") == site]
        bad = [r for r in runs if r.state is not None and (r.state.is_failed() or r.state.is_crashed())]
        failed_tasks = _failed_stages(client, bad)
        flows = {f.id: f.name for f in client.read_flows(flow_filter=FlowFilter(name=FlowFilterName(any_=list(FLOWS))))}
    out = []
    for r in runs:
        p = r.parameters
        out.append({"id": str(r.id), "name": r.name, "flow": flows.get(r.flow_id, "?"), "site": p.get("site"),
                    "round": p.get("round") if flows.get(r.flow_id) != "reference-survey" else 0,
                    "state": r.state_name, "started": r.start_time.isoformat() if r.start_time else None,
                    "runs": r.run_count, "failed_stage": failed_tasks.get(r.id),
                    "message": (r.state.message or "")[:200] if r.state is not None and r.state.is_final()
                    and not r.state.is_completed() else None,
                    "deployment": str(r.deployment_id) if r.deployment_id else None})
    return out


def _failed_stages(client, bad: list, settle_s: float = 30.0, wait_s: float = 5.0) -> dict[Any, str]:
    """{flow run id: the stage (task name) that failed} for the failed flow runs `bad`. Prefect
    records task-run states from events, after the flow run's own state: a run that ended less
    than `settle_s` ago may not show its failed task yet (a loaded machine, seconds), so those are
    read again for up to `wait_s`."""
    import time
    from datetime import datetime, timezone

    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    out: dict[Any, str] = {}
    if not bad:
        return out
    now = datetime.now(timezone.utc)
    recent = {r.id for r in bad if r.end_time is None or (now - r.end_time).total_seconds() < settle_s}
    deadline = time.monotonic() + wait_s
    while True:
        for t in client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[r.id for r in bad]))):
            if t.state is not None and (t.state.is_failed() or t.state.is_crashed()):
                out.setdefault(t.flow_run_id, t.name.rsplit("-", 1)[0])
        if not (recent - set(out)) or time.monotonic() > deadline:
            return out
        time.sleep(0.25)


def read_run(flow_run_id: str):
    import uuid

    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectNotFound

    try:
        run_uuid = uuid.UUID(flow_run_id)
    except ValueError:
        raise InputError(f"{flow_run_id!r} is not a flow-run id (a UUID, as `oscd runs` shows)") from None
    with get_client(sync_client=True) as client:
        try:
            run = client.read_flow_run(run_uuid)
        except ObjectNotFound:
            raise InputError(f"no flow run {flow_run_id} in this Prefect database "
                             f"({os.environ.get('PREFECT_API_URL') or os.environ.get('PREFECT_HOME')})") from None
        return run, client.read_flow(run.flow_id).name


def retry_in_place(run, fn, echo=print) -> dict | None:
    """Retry a failed flow run as the same run (its history in the UI stays one run, its
    run count grows): the run goes back to Scheduled ("AwaitingRetry"); a deployment's run
    is then picked up by the process serving it, any other run is executed here, with its
    recorded parameters. Finished heavy stages come from Prefect's result cache."""
    from prefect.client.orchestration import get_client
    from prefect.states import Scheduled

    with get_client(sync_client=True) as client:
        client.set_flow_run_state(run.id, Scheduled(name="AwaitingRetry", message="oscd retry"), force=True)
        if run.deployment_id is not None:
            echo(f"flow run {run.id} rescheduled in place; the process serving its deployment (oscd serve) runs it")
            return None
        run = client.read_flow_run(run.id)
    from prefect.flow_engine import run_flow

    return run_flow(fn, flow_run=run, parameters=dict(run.parameters), return_type="result")
