"""A campaign on an S3-compatible object store for real (issue 15): moto's standalone
server on a free 127.0.0.1 port is the S3 endpoint of icechunk, reached through the
environment (AWS_ENDPOINT_URL_S3, AWS_ACCESS_KEY_ID, ...) as a user would. The tiny site's
reference survey and an inspection round run through the flows; a writer SIGKILLed in
the middle of a commit leaves the store at its last commit; history, site list and export
go through the CLI; a round's bytes on S3 are compared with the same round on a local
copy of the store."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import campaign_helpers as ch
from campaign_helpers import oscd

boto3 = pytest.importorskip("boto3", reason="test dependency: pip install 'oscd[dev]'")
moto_server = pytest.importorskip("moto.server", reason="test dependency: pip install 'oscd[dev]'")

REPO = Path(__file__).resolve().parents[1]
BUCKET = "oscd-campaigns"
PREFIX = "campaign"
ROOT = f"s3://{BUCKET}/{PREFIX}"


class RefGate:
    """WSGI middleware in front of moto: once armed, lets `passes` updates of the site's
    branch ref through, then holds the next one (the atomic last step of an icechunk
    commit, after its chunks, manifests and snapshot are uploaded) until the test has
    killed the writer, and refuses it. So the writer dies in the middle of a commit."""

    def __init__(self, app):
        self.app = app
        self.passes: int | None = None
        self.held = threading.Event()
        self.release = threading.Event()

    def __call__(self, environ, start_response):
        is_ref = environ["REQUEST_METHOD"] == "PUT" and environ["PATH_INFO"].endswith("/refs/branch.main/ref.json")
        if is_ref and self.passes is not None:
            if self.passes == 0:
                self.held.set()
                self.release.wait(60)
                start_response("503 Service Unavailable", [("Content-Type", "text/plain")])
                return [b"held by the test"]
            self.passes -= 1
        return self.app(environ, start_response)


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """moto's S3 server on 127.0.0.1 (port 0: the OS picks a free one), a bucket, and the
    environment a user sets to point a campaign at it."""
    import logging

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    # moto's ThreadedMotoServer exposes no middleware hook: wrap its werkzeug server's app
    gate = server._server.app = RefGate(server._server.app)
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    env = {"AWS_ENDPOINT_URL_S3": endpoint, "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
           "AWS_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true",
           "AWS_CONFIG_FILE": os.devnull, "AWS_SHARED_CREDENTIALS_FILE": os.devnull,
           "XDG_CACHE_HOME": str(tmp_path_factory.mktemp("cache"))}   # where the site locks go
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        for k in ("AWS_PROFILE", "AWS_ENDPOINT_URL", "AWS_SESSION_TOKEN", "OSCD_STORAGE_OPTIONS"):
            mp.delenv(k, raising=False)
        client = boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1")
        client.create_bucket(Bucket=BUCKET)
        try:
            yield {"endpoint": endpoint, "client": client, "gate": gate, "cache": Path(env["XDG_CACHE_HOME"])}
        finally:
            gate.release.set()
            server.stop()


def objects(s3, under: str = PREFIX) -> dict[str, int]:
    """key → size of every object under a prefix of the bucket."""
    out = {}
    for page in s3["client"].get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=f"{under}/"):
        out.update({o["Key"]: o["Size"] for o in page.get("Contents", [])})
    return out


# ---------------------------------------------------------------------------------------
# options from the environment (no flows)
# ---------------------------------------------------------------------------------------
def test_storage_options_come_from_the_environment(s3, monkeypatch):
    from oscd_core.errors import InputError, StoreError
    from storage import urls

    opts = urls.resolve_options(ROOT)
    assert opts == {"endpoint_url": s3["endpoint"], "allow_http": True, "force_path_style": True,
                    "region": "us-east-1", "from_env": True}   # credentials: icechunk reads AWS_* itself
    monkeypatch.setenv("OSCD_STORAGE_OPTIONS", '{"region": "eu-west-1", "force_path_style": false}')
    assert urls.resolve_options(ROOT)["force_path_style"] is False
    assert urls.resolve_options(ROOT, {"region": "eu-central-1"})["region"] == "eu-central-1"
    keys = urls.resolve_options(ROOT, {"access_key_id": "k", "secret_access_key": "s"})
    assert "from_env" not in keys
    with pytest.raises(InputError, match=r"unknown s3:// storage option\(s\) endpoint;"):
        urls.resolve_options(ROOT, {"endpoint": "http://x"})
    monkeypatch.setenv("OSCD_STORAGE_OPTIONS", "{region")
    with pytest.raises(InputError, match="OSCD_STORAGE_OPTIONS is not valid JSON"):
        urls.resolve_options(ROOT)
    monkeypatch.delenv("OSCD_STORAGE_OPTIONS")
    assert urls.resolve_options("gs://b/p") == {"from_env": True}
    with pytest.raises(StoreError, match="listing a gs:// campaign is not supported"):
        urls.object_children("gs://b/p")
    with pytest.raises(StoreError, match="has no bucket"):
        urls.storage_for("s3:///p")


def test_empty_and_missing_campaigns_on_s3(s3):
    import pickle

    from oscd_core.errors import StoreError
    from storage import CampaignStore

    empty = CampaignStore(f"s3://{BUCKET}/nothing-here")
    assert empty.list_sites() == [] and not empty.site_exists("x")
    with pytest.raises(StoreError, match="unknown site 'x' in s3://.*has no sites yet"):
        empty.site("x")
    with pytest.raises(StoreError, match="cannot read site 'x' in s3://no-such-bucket/c: .*check the URL"):
        CampaignStore("s3://no-such-bucket/c").site_exists("x")
    with pytest.raises(StoreError, match="cannot list s3://no-such-bucket/c"):
        CampaignStore("s3://no-such-bucket/c").list_sites()
    site = empty.create_site("s")
    assert b"testing" not in pickle.dumps(site)   # credentials stay in the environment
    assert pickle.loads(pickle.dumps(site)).head() == site.head()


def test_two_hosts_racing_on_one_site_lose_no_commit(s3, tmp_path):
    """The site lock is per host; two hosts (two lock folders here) writing one site at
    once: the slower commit fails with a StoreError (the ref update is conditional)."""
    from oscd_core.errors import StoreError
    from storage import CampaignStore

    root = f"s3://{BUCKET}/race"
    a = CampaignStore(root, lock_dir=tmp_path / "host-a").create_site("s")
    b = CampaignStore(root, lock_dir=tmp_path / "host-b").site("s")
    with pytest.raises(StoreError, match="changed by another writer"):
        with a.stage("note", round=0) as tx_a:
            tx_a.set_site(host="a")
            with b.stage("note", round=0) as tx_b:
                tx_b.set_site(host="b")
    assert a.info().attrs["host"] == "b" and len(a.history()) == 3   # initial, create, b's note


@pytest.fixture(scope="module")
def surveyed(s3):
    """The tiny site's reference survey, run by the flow straight into the bucket."""
    ch.prefect_harness()
    from flows.campaign import reference_survey
    from storage import CampaignStore

    ref = ch.tiny_site() / "reference_scene"
    out = reference_survey(ch.SITE, str(ref / "images"), ROOT, colmap=str(ref / "sparse_gt"), train=ch.TRAIN)
    site = CampaignStore(ROOT).site(ch.SITE)
    return {"out": out, "splat": site.reference_splat(as_numpy=True), "bytes": sum(objects(s3).values())}


# ---------------------------------------------------------------------------------------
def test_reference_survey_on_s3(s3, surveyed):
    from storage import CampaignStore

    campaign = CampaignStore(ROOT)
    assert campaign.list_sites() == [ch.SITE]
    site = campaign.site(ch.SITE)
    assert site.completed_rounds() == [0]
    head = site.history()[0]
    assert head.stage == "survey" and head.flow_run_id and "round-000" in head.tags
    assert len(surveyed["splat"]["means"]) == surveyed["out"]["gaussians"] > 100
    keys = objects(s3)
    assert f"{PREFIX}/{ch.SITE}/refs/tag.round-000/ref.json" in keys
    assert site.disk_bytes() == sum(keys.values()) == surveyed["bytes"]
    # what stays local even for an object store: the site locks (under $XDG_CACHE_HOME)
    assert campaign.lock_dir.is_relative_to(s3["cache"]) and not Path("s3:").exists()


_KILLED_WRITER = r"""
import sys
import campaign_helpers as ch
from campaign_helpers import oscd
from flows.campaign import inspection_round

inspection_round(ch.SITE, sys.argv[1], sys.argv[2], change=ch.CHANGE, refine_steps=ch.REFINE_STEPS, batch_frames=4)
"""


def test_writer_killed_mid_commit_leaves_the_last_commit(s3, surveyed, tmp_path):
    """A round's writer (the inspection_round flow in a subprocess, reporting to this
    session's Prefect API) is SIGKILLed while it commits its first batch of masks."""
    from prefect.settings import PREFECT_API_URL

    from storage import CampaignStore

    site = CampaignStore(ROOT).site(ch.SITE)
    before = [c.snapshot_id for c in site.history()]
    images, _ = ch.round_dirs(1)
    gate = s3["gate"]
    gate.passes = 1          # the round's "start" commit goes through, its first batch is held
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")]),
           "PREFECT_API_URL": str(PREFECT_API_URL.value()), "OMP_NUM_THREADS": "1"}   # as conftest.py
    log = tmp_path / "writer.log"
    with open(log, "wb") as err:
        proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(images), ROOT], env=env, stderr=err)
    try:
        assert gate.held.wait(150), log.read_text()[-3000:]
        start = site.history()[0]         # the last commit, made by the writer
        holder = site.lock_holder()
        assert holder and holder["pid"] == proc.pid
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        gate.passes = None
        gate.release.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert start.stage == "detect" and start.round == 1 and start.metadata["batch"] == 0
    # the killed writer's lease on the site's concurrency slot expires, but only a Prefect server
    # that runs its services (`oscd server`) revokes it; this session's test API does not: free
    # the slot as that service would, so the next round of this site can run
    from prefect.client.orchestration import get_client

    from flows.ops import site_limit_name

    with get_client(sync_client=True) as client:
        client.delete_global_concurrency_limit_by_name(site_limit_name(ch.SITE))

    reopened = CampaignStore(ROOT).site(ch.SITE)
    assert reopened.head() == start.snapshot_id
    assert [c.snapshot_id for c in reopened.history()] == [start.snapshot_id, *before]
    assert reopened.completed_rounds() == [0] and sorted(reopened.repo.list_tags()) == ["round-000"]
    rnd = reopened.view().root["rounds"]["001"]
    assert rnd.attrs["status"] == "running" and rnd["frames/names"].shape == (0,)
    splat = reopened.reference_splat(as_numpy=True)
    for key, arr in surveyed["splat"].items():
        np.testing.assert_array_equal(splat[key], arr)
    # the killed commit got as far as uploading its snapshot: there, but on no branch
    snapshots = {k.rsplit("/", 1)[1] for k in objects(s3, f"{PREFIX}/{ch.SITE}/snapshots")}
    assert len(snapshots - {c.snapshot_id for c in reopened.history()}) == 1
    with reopened.writing(owner="after-the-kill"):   # the dead writer's lock is gone
        pass


def _download(s3, dest: Path) -> Path:
    """A local copy of the whole campaign (icechunk's local layout = its object keys)."""
    for key in objects(s3):
        path = dest / key[len(PREFIX) + 1:]
        path.parent.mkdir(parents=True, exist_ok=True)
        s3["client"].download_file(BUCKET, key, str(path))
    return dest


def test_round_history_export_and_bytes_on_s3(s3, surveyed, tmp_path, capsys):
    """The next round after the killed one (it restarts round 1), then history, site list
    and export through the CLI; the round's bytes on S3 vs the same round on a local copy."""
    from flows.campaign import inspection_round
    from storage import CampaignStore

    local_root = _download(s3, tmp_path / "local")
    images, gt = ch.round_dirs(1)
    kwargs = dict(gt=str(gt), change=ch.CHANGE, refine_steps=ch.REFINE_STEPS, batch_frames=4, update_preset=ch.UPDATE)
    grown = {}
    for root in (ROOT, str(local_root)):
        site = CampaignStore(root).site(ch.SITE)
        size = site.disk_bytes()
        out = inspection_round(ch.SITE, str(images), root, **kwargs)
        assert out["round"] == 1 and out["frames"] == 6 and 0 <= out["f1"] <= 1
        grown[root] = site.disk_bytes() - size
    assert sum(objects(s3).values()) == CampaignStore(ROOT).site(ch.SITE).disk_bytes()
    with capsys.disabled():
        print(f"\nbytes: survey {surveyed['bytes']} on S3; round 1: {grown[ROOT]} on S3, "
              f"{grown[str(local_root)]} on a local store")
    assert 0.5 < grown[ROOT] / grown[str(local_root)] < 2

    site = CampaignStore(ROOT).site(ch.SITE)
    assert site.completed_rounds() == [0, 1]
    summary = site.round_summary(1)
    assert summary.status == "complete" and summary.frames == 6
    code, out, err = oscd("history", ch.SITE, "--json", "--store", ROOT, capsys=capsys)
    assert code == 0, err
    hist = json.loads(out)
    assert [r["tag"] for r in hist["rounds"]] == ["round-001"]
    assert hist["commits"][0]["stage"] == "update" and "round-001" in hist["commits"][0]["tags"]
    code, out, err = oscd("site", "list", "--store", ROOT, capsys=capsys)
    assert code == 0 and out.split()[0] == ch.SITE, err
    for r in (0, 1):
        ply = tmp_path / f"after-{r}.ply"
        code, out, err = oscd("export", ch.SITE, "--round", str(r), "--ply", str(ply), "--store", ROOT, capsys=capsys)
        assert code == 0 and ply.stat().st_size > 0, err
    assert len(site.reference_splat(round=0)) == len(surveyed["splat"]["means"])
