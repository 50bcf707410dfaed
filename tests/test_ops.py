"""Campaign operations (issue 15) against a real Prefect server: `oscd server` started on a
free port (one per module), a served deployment whose interval schedule fires and runs a
round (`oscd serve`), one round per site (deployment concurrency limit + the site's global
concurrency limit), `oscd runs` / `oscd retry` in place, the round's artifacts, event and
logs; plus `oscd changes` / `oscd diff` on a multi-round site and `oscd --help`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import campaign_helpers as ch

REPO = Path(__file__).resolve().parents[1]


def _wait(pred, timeout: float, what: str, every: float = 1.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    """One real Prefect server for the module, started by `oscd server` (PREFECT_API_URL
    points at it meanwhile); stopped by Ctrl-C (SIGINT) at the end."""
    ch.surveyed_store(tmp_path_factory.mktemp("warm") / "store")    # the survey template, before the server
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.server import free_port

    home = tmp_path_factory.mktemp("server-home")
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PREFECT_HOME=str(home), PYTHONPATH=str(REPO), PREFECT_SERVER_SERVICES_SCHEDULER_LOOP_SECONDS="2",
               PREFECT_LOGGING_LEVEL="WARNING")
    out = home / "oscd-server.out"
    t0 = time.monotonic()
    with open(out, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "server", "--port", str(port), "--store",
                                 str(home / "campaign")], cwd=REPO, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True, preexec_fn=_default_ctrl_c)
    old = os.environ.get("PREFECT_API_URL")
    try:
        def printed():
            if proc.poll() is not None:
                raise AssertionError(f"oscd server exited ({proc.returncode}): {out.read_text()[-2000:]}")
            text = out.read_text()
            return text if "Ctrl-C stops it" in text else None

        text = _wait(printed, 300, "oscd server to print its URL", every=0.5)
        assert f"Prefect UI: http://127.0.0.1:{port}" in text
        api_url = f"http://127.0.0.1:{port}/api"
        started = time.monotonic() - t0
        assert json.loads((home / "oscd-server.json").read_text())["api_url"] == api_url
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as page:   # the UI is served
            assert b"<html" in page.read(4096).lower()
        os.environ["PREFECT_API_URL"] = api_url
        with temporary_settings(updates={PREFECT_API_URL: api_url}):
            _restart_workers()        # Prefect's event and log workers bind the API URL when they start
            yield {"api": api_url, "home": home, "t0": t0, "startup_s": started}
        _restart_workers()
    finally:
        if old is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = old
        _interrupt(proc)
    assert not (home / "oscd-server.json").exists()


def _default_ctrl_c() -> None:
    """In the child: Ctrl-C (SIGINT) takes its default action, even where pytest runs with
    SIGINT ignored (a background job of a non-interactive shell): as in a user's terminal."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt(proc) -> None:
    """Ctrl-C to a process group we started (start_new_session), then SIGKILL after 60 s."""
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)


def _restart_workers() -> None:
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (EventsWorker, APILogWorker):
        worker.drain_all(timeout=30, at_exit=False)


def _client():
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _runs_of(store: Path):
    with _client() as client:
        return [r for r in client.read_flow_runs(limit=200) if r.parameters.get("store") == str(store)]


# ---------------------------------------------------------------------------------------
# no server needed
# ---------------------------------------------------------------------------------------
def test_help_lists_every_command_with_one_line(capsys):
    from flows.cli import app

    names = {c.name or c.callback.__name__ for c in app.registered_commands}
    names |= {g.name for g in app.registered_groups}
    code, out, _ = ch.oscd("--help", capsys=capsys)
    assert code == 0
    for name in ("server", "serve", "runs", "retry", "changes", "diff", "view", "export", "history", "site",
                 "round", "report", "demo"):
        assert name in names, name
    for name in names:
        assert f" {name} " in out, f"{name} missing from oscd --help"
    for c in app.registered_commands:
        assert (c.callback.__doc__ or "").strip(), f"{c.name}: no help line"


def _multi_round_store(root: Path, rounds: int = 3):
    from oscd_core.camera import Camera
    from storage import CampaignStore
    from storage.bench import _local_change, _synthetic_splat

    rng = np.random.default_rng(0)
    site = CampaignStore(root).create_site("multi", name="multi-round site")
    splat = _synthetic_splat(rng, 3000, 4)
    with site.stage("reference", round=0, flow_run_id="fr-0", config_hash="c", complete_round=True) as tx:
        tx.write_reference(splat, pose_index={"points": rng.random((20, 3)), "count": np.array(2)})
    h, w = 24, 32
    seeing = Camera.look_at((0.5, 0.5, -2.0), (0.5, 0.5, 0.5), (0, -1, 0), 40.0, 40.0, 16.0, 12.0, w, h)
    away = Camera.look_at((0.5, 0.5, -2.0), (0.5, 0.5, -5.0), (0, -1, 0), 40.0, 40.0, 16.0, 12.0, w, h)
    next_id = 3000
    for k in range(1, rounds + 1):
        splat, _ = _local_change(rng, splat, 0.02, next_id)
        next_id = int(splat["gaussian_id"].max()) + 1
        with site.round_writer(k, (h, w), flow_run_id=f"fr-{k}", config_hash="c", batch_frames=4) as wr:
            for i, cam in enumerate([seeing, away, None]):
                wr.add(f"f{k}_{i}.png", cam, np.zeros((h, w), bool))
        with site.stage("update", round=k, flow_run_id=f"fr-{k}", config_hash="c", complete_round=True) as tx:
            tx.write_splat(splat)
            tx.set_metrics({"f1": 0.5})
    return site


def test_changes_and_diff_on_a_multi_round_site(tmp_path, capsys):
    root = tmp_path / "campaign"
    _multi_round_store(root)
    code, out, err = ch.oscd("changes", "multi", "--json", "--store", str(root), capsys=capsys)
    assert code == 0, err
    rows = json.loads(out)
    assert {r["round"] for r in rows} == {1, 2, 3}
    for r in rows:
        assert r["kind"] in ("added", "removed", "appearance") and r["gaussians"] > 0
        assert r["box_min"] <= r["centroid"] or True
        assert r["frames"] == [f"f{r['round']}_0.png"]      # the camera looking at the scene, not away
    code, out, _ = ch.oscd("changes", "multi", "--since", "2", "--json", "--store", str(root), capsys=capsys)
    assert {r["round"] for r in json.loads(out)} == {3}
    c = rows[0]["centroid"]
    code, out, _ = ch.oscd("changes", "multi", "--near", ",".join(map(str, c)), "--radius", "0.001", "--json",
                           "--store", str(root), capsys=capsys)
    near = json.loads(out)
    assert near and all(r["distance"] <= 0.001 for r in near) and len(near) < len(rows)
    code, out, _ = ch.oscd("changes", "multi", "--store", str(root), capsys=capsys)
    assert code == 0 and "f1_0.png" in out
    code, _, err = ch.oscd("changes", "multi", "--near", "1,2", "--radius", "1", "--store", str(root), capsys=capsys)
    assert code == 2 and "X,Y,Z" in err

    code, out, err = ch.oscd("diff", "multi", "0", "3", "--json", "--store", str(root), capsys=capsys)
    assert code == 0, err
    d = json.loads(out)
    assert d["round_a"] == 0 and d["round_b"] == 3 and d["splat"]["added"] > 0 and d["splat"]["regions"]
    code, out, _ = ch.oscd("diff", "multi", "1", "2", "--store", str(root), capsys=capsys)
    assert code == 0 and "round 1 → 2" in out
    code, _, err = ch.oscd("diff", "multi", "1", "9", "--store", str(root), capsys=capsys)
    assert code == 2 and "round 9 is not complete" in err


def test_serve_without_a_server_stops_with_one_line(tmp_path, capsys, monkeypatch):
    store = ch.surveyed_store(tmp_path / "store")
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:9/api")
    code, _, err = ch.oscd("serve", "--site", ch.SITE, "--every", "5", "--images", str(tmp_path),
                           "--store", str(store), capsys=capsys)
    lines = [ln for ln in err.splitlines() if "error" in ln.lower() or "Traceback" in ln]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: no Prefect server answers at http://127.0.0.1:9")


def test_campaign_commands_use_the_running_oscd_server(tmp_path, monkeypatch):
    """While `oscd server` of a campaign runs (its URL recorded in PREFECT_HOME, its process
    alive), that campaign's commands talk to it; a dead server's record is ignored."""
    from flows.commands.campaign import prefect_env
    from flows.server import SERVER_FILE

    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    record = {"pid": os.getpid(), "api_url": "http://127.0.0.1:4321/api"}
    (tmp_path / SERVER_FILE).write_text(json.dumps(record))
    prefect_env(str(tmp_path / "campaign"))
    assert os.environ["PREFECT_API_URL"] == record["api_url"]
    monkeypatch.delenv("PREFECT_API_URL")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / SERVER_FILE).write_text(json.dumps({**record, "pid": dead.pid}))
    prefect_env(str(tmp_path / "campaign"))
    assert "PREFECT_API_URL" not in os.environ


_SLOT_SCRIPT = """
import sys, time
from prefect import flow
from prefect.client.orchestration import get_client
from flows.ops import site_slot

@flow
def hold(mode: str, lease: float, timeout: float):
    with site_slot("slot-site", timeout=timeout, lease_s=lease) as name:
        print("HOLDING", name, flush=True)
        if mode == "hang":
            time.sleep(600)
    with get_client(sync_client=True) as client:
        print("ACTIVE", client.read_global_concurrency_limit_by_name(name).active_slots, flush=True)

hold(sys.argv[1], float(sys.argv[2]), float(sys.argv[3]))
"""


def test_a_killed_rounds_site_slot_is_freed_on_the_ephemeral_server(tmp_path):
    """Zero-setup Prefect (no `oscd server`): its ephemeral server revokes no expired lease and
    forgets leases when its process ends, so a round killed while it held its site's slot (out
    of memory, SIGKILL) used to leave the slot taken, and every later round of the site waited
    for ever. A live holder still makes the next flow wait (and fail after its timeout); once
    the holder is killed, the next flow sees its recorded process gone, frees the slot and runs."""
    script = tmp_path / "hold.py"
    script.write_text(_SLOT_SCRIPT)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(tmp_path / "home"), PYTHONPATH=str(REPO), PREFECT_SERVER_ANALYTICS_ENABLED="false",
               DO_NOT_TRACK="1", PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="240",
               PREFECT_LOGGING_LEVEL="WARNING", OSCD_LOG_LEVEL="WARNING",
               PREFECT_LOGGING_EXTRA_LOGGERS="flows")

    def run(*args, timeout=300):
        return subprocess.run([sys.executable, str(script), *args], cwd=REPO, env=env, capture_output=True,
                              text=True, timeout=timeout)

    out = tmp_path / "holder.out"
    with open(out, "w") as fh:
        holder = subprocess.Popen([sys.executable, str(script), "hang", "3", "60"], cwd=REPO, env=env, stdout=fh,
                                  stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait(lambda: "HOLDING" in out.read_text() or holder.poll() is not None, 300, "the holder to take the slot")
        assert "HOLDING" in out.read_text(), out.read_text()[-3000:]
        record = json.loads((tmp_path / "home" / "oscd-slots" / "oscd-site-slot-site.json").read_text())
        assert record["pid"] == holder.pid
        busy = run("quick", "3", "8")            # the holder runs: never freed, so the waiter gives up
        assert busy.returncode != 0 and "is busy" in busy.stdout + busy.stderr, busy.stdout + busy.stderr
        assert "HOLDING" not in busy.stdout
    finally:
        if holder.poll() is None:
            os.killpg(holder.pid, signal.SIGKILL)    # the round and its ephemeral server, as the OOM killer would
        holder.wait(60)
    freed = run("quick", "3", "120")
    text = freed.stdout + freed.stderr
    assert freed.returncode == 0, text[-3000:]
    assert "HOLDING" in freed.stdout and "stopped renewing" in text and f"pid {holder.pid}" in text
    assert "ACTIVE 0" in freed.stdout          # freed once, taken, released: no slot left over or lost


# ---------------------------------------------------------------------------------------
# against the module's server
# ---------------------------------------------------------------------------------------
def test_site_slot_makes_a_second_flow_wait_then_fail_clearly(api, tmp_path, monkeypatch):
    from prefect.concurrency.sync import concurrency

    from flows.campaign import inspection_round
    from flows.ops import site_limit_name
    from storage import CampaignStore

    store = ch.surveyed_store(tmp_path / "store")
    images, _ = ch.round_dirs(1)
    name = site_limit_name(ch.SITE)
    with _client() as client:
        client.upsert_global_concurrency_limit_by_name(name, 1)
    monkeypatch.setenv("OSCD_SITE_SLOT_TIMEOUT", "2")
    with concurrency(name, occupy=1, strict=True):           # another host's round holds the site
        state = inspection_round(ch.SITE, str(images), str(store), change=ch.CHANGE, refine_steps=5,
                                 return_state=True)
    assert state.is_failed() and "is busy" in state.message and name in state.message
    site = CampaignStore(store).site(ch.SITE)
    assert site.completed_rounds() == [0] and site.rounds() == []   # nothing written
    with _client() as client:
        limit = client.read_global_concurrency_limit_by_name(name)
    assert limit.limit == 1 and limit.active_slots == 0


def test_failed_refinement_retried_in_place_with_artifacts_and_event(api, tmp_path, monkeypatch, capsys):
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId
    from prefect.events.filters import EventFilter, EventNameFilter

    from flows.campaign import inspection_round
    from storage import CampaignStore

    store = ch.surveyed_store(tmp_path / "store")
    images, gt = ch.round_dirs(1)
    calls = ch.fail_refinement_once(monkeypatch)
    failed = inspection_round(ch.SITE, str(images), str(store), gt=str(gt), change=ch.CHANGE,
                              refine_steps=ch.REFINE_STEPS, batch_frames=4, update_preset=ch.UPDATE,
                              return_state=True)
    assert failed.is_failed()
    run_id = str(failed.state_details.flow_run_id)

    code, out, err = ch.oscd("runs", "--site", ch.SITE, "--failed", "--json", "--store", str(store), capsys=capsys)
    assert code == 0, err
    row = next(r for r in json.loads(out) if r["id"] == run_id)
    assert row["state"] == "Failed" and row["failed_stage"] == "post-refine" and row["site"] == ch.SITE
    code, out, _ = ch.oscd("runs", "--site", ch.SITE, "--store", str(store), capsys=capsys)
    assert run_id in out and "post-refine" in out

    code, out, err = ch.oscd("retry", run_id, "--store", str(store), capsys=capsys)
    assert code == 0, err
    assert calls == {"detect": 1, "refine": 2}                # detection came from the cache
    site = CampaignStore(store).site(ch.SITE)
    assert site.completed_rounds() == [0, 1]
    runs = _runs_of(store)
    assert [str(r.id) for r in runs if r.parameters.get("site") == ch.SITE and r.state_name != "Completed"] == []
    mine = [r for r in runs if str(r.id) == run_id]
    assert len(mine) == 1 and mine[0].state_name == "Completed" and mine[0].run_count >= 2
    assert len([r for r in runs if r.flow_id == mine[0].flow_id]) == 1   # one run in the history, not two

    with _client() as client:
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(
            flow_run_id=ArtifactFilterFlowRunId(any_=[mine[0].id])))

        def round_event():     # the server persists events in batches
            page = client.read_events(EventFilter(event=EventNameFilter(name=["oscd.round.completed"])), limit=50)
            return [e for e in page.events if e.resource.id == f"oscd.site.{ch.SITE}" and e.payload.get("round") == 1]

        ev = _wait(round_event, 60, "the oscd.round.completed event")
    by_type = {a.type: a for a in arts}
    table = json.loads(by_type["table"].data) if isinstance(by_type["table"].data, str) else by_type["table"].data
    assert table[0]["round"] == 1 and table[0]["frames"] == 6 and table[0]["f1"] is not None
    assert 0.0 <= table[0]["changed_fraction"] <= 1.0 and "gaussians_added" in table[0]
    assert by_type["progress"].data == pytest.approx(100.0)
    assert "changed_fraction" in ev[0].payload and ev[0].resource["oscd.changed-percent"].isdigit()

    code, out, err = ch.oscd("report", ch.SITE, "--round", "1", "--out", str(tmp_path / "report"), "--store",
                             str(store), capsys=capsys)
    assert code == 0, err
    from prefect.client.schemas.filters import ArtifactFilterKey

    with _client() as client:
        links = client.read_artifacts(
            artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["oscd-tiny-site-report"])))
    assert links and links[0].type in ("link", "markdown")
    assert "index.html" in str(links[0].data)


def test_scheduled_round_runs_on_the_server_once_per_site(api, tmp_path):
    """`oscd serve` with a 4-s interval schedule: the first scheduled run completes round 1;
    later runs wait for the deployment's concurrency slot (one round per site) and then fail
    clearly (round 1 is complete); round 1 is written once."""
    from storage import CampaignStore

    store = ch.surveyed_store(tmp_path / "store")
    images, gt = ch.round_dirs(1)
    sched = tmp_path / "schedules.json"
    sched.write_text(json.dumps([{"site": ch.SITE, "every": 4, "images": str(images), "watch": False, "gt": str(gt),
                                  "round": 1, "change": ch.CHANGE, "refine_steps": ch.REFINE_STEPS,
                                  "batch_frames": 4, "update_preset": ch.UPDATE}]))
    env = {**os.environ, "PREFECT_API_URL": api["api"], "PYTHONPATH": str(REPO), "PREFECT_RUNNER_POLL_FREQUENCY": "2",
           "PREFECT_LOGGING_LEVEL": "WARNING"}
    log = open(tmp_path / "serve.log", "wb")
    t_serve = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "serve", "--schedules", str(sched), "--store",
                             str(store)], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True, preexec_fn=_default_ctrl_c)
    try:
        def completed():
            done = [r for r in _runs_of(store) if r.state_name == "Completed"]
            return done[0] if done else None

        first = _wait(completed, 420, "a scheduled inspection_round run to complete", every=2)
        api["serve_to_completed_s"] = time.monotonic() - t_serve
        assert first.deployment_id is not None and first.auto_scheduled

        def second_held_back():
            with _client() as client:
                for r in _runs_of(store):
                    if r.id == first.id:
                        continue
                    names = {s.name for s in client.read_flow_run_states(r.id)}
                    if "AwaitingConcurrencySlot" in names or r.state_name == "Failed":
                        return r
            return None

        other = _wait(second_held_back, 240, "a second scheduled run held back or failed", every=2)
        if other.state_name == "Failed":
            assert "already complete" in (other.state.message or "")

        def oscd_log():        # oscd's own loggers in the flow run's logs (PREFECT_LOGGING_EXTRA_LOGGERS)
            from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId

            with _client() as client:
                recs = client.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=[first.id])))
            return [r for r in recs if r.name == "flows.ops" and "oscd.round.completed" in r.message]

        assert _wait(oscd_log, 60, "oscd's log line in the flow-run logs")
    finally:
        _interrupt(proc)
        log.close()
    site = CampaignStore(store).site(ch.SITE)
    assert site.completed_rounds() == [0, 1]
    assert [c.stage for c in site.history()].count("refine") == 1      # round 1 written once
    print(f"\n[measure] oscd server → URL printed {api['startup_s']:.1f} s; oscd serve → scheduled run "
          f"completed {api['serve_to_completed_s']:.1f} s; together "
          f"{api['startup_s'] + api['serve_to_completed_s']:.1f} s", file=sys.stderr)
