"""Tests of the campaign store (storage/): round trip, time travel, transactions
(an exception and a SIGKILL mid-write), the writer lock and the history queries."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from oscd_core.camera import Camera
from oscd_core.errors import InputError, StoreError
from storage import CampaignStore, StoreSettings
from storage.bench import _local_change, _synthetic_splat
from storage.schema import SPLAT_FIELDS

REPO = Path(__file__).resolve().parents[1]
H, W = 24, 32
CAM = Camera(40.0, 40.0, 16.0, 12.0, W, H)


def _settings(**kw):
    return StoreSettings(chunk_rows=1024, frame_chunk=4, **kw)


def _splat(n=5000, seed=0):
    return _synthetic_splat(np.random.default_rng(seed), n, 4)


def _by_id(arrays):
    order = np.argsort(arrays["gaussian_id"])
    return {k: v[order] for k, v in arrays.items()}


def _assert_splat_equal(a, b):
    a, b = _by_id(a), _by_id(b)
    for name in SPLAT_FIELDS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def _pose_index():
    rng = np.random.default_rng(1)
    return {"points": rng.random((50, 3)), "descriptors": rng.random((50, 16)).astype(np.float16),
            "image_names": np.array(["a.png", "b.png"]), "count": np.array(7)}


def _survey(site, splat):
    with site.stage("reference", round=0, flow_run_id="fr-0", config_hash="cfg0", complete_round=True) as tx:
        tx.write_reference(splat, pose_index=_pose_index(), pose_index_attrs={"detector": "xfeat", "k": 4})


def _run_round(site, k, splat, rng, n_frames=6, batch=4):
    masks = rng.random((n_frames, H, W)) > 0.8
    cams = [CAM.with_pose(np.eye(3), np.array([0.0, 0.0, float(i)])) if i % 3 else None for i in range(n_frames)]
    with site.round_writer(k, (H, W), flow_run_id=f"fr-{k}", config_hash="cfg", batch_frames=batch) as w:
        for i in range(n_frames):
            w.add(f"img_{i:03d}.png", cams[i], masks[i])
    refined = masks & (rng.random(masks.shape) > 0.5)
    with site.stage("refine", round=k, flow_run_id=f"fr-{k}", config_hash="cfg") as tx:
        tx.write_masks("refined", refined)
        tx.write_cues(rng.random((n_frames, H, W)))
        tx.set_timings({"refine_s": 1.5})
    with site.stage("update", round=k, flow_run_id=f"fr-{k}", config_hash="cfg", complete_round=True) as tx:
        stats = tx.write_splat(splat)
        tx.set_metrics({"f1": 0.6, "miou": 0.45})
    return masks, refined, cams, stats


@pytest.fixture
def campaign(tmp_path):
    return CampaignStore(tmp_path / "campaign", settings=_settings())


@pytest.fixture
def surveyed(campaign):
    site = campaign.create_site("bridge", name="Bridge A", cameras={"drone": CAM})
    splat = _splat()
    _survey(site, splat)
    return site, splat


# ---------------------------------------------------------------------------------------
def test_round_trip(surveyed):
    site, splat = surveyed
    got = site.reference_splat(as_numpy=True)
    _assert_splat_equal(got, splat)
    # stored in Morton order: consecutive rows are spatially close
    stored = site.view().root["reference/splat/means"][:]
    assert np.linalg.norm(np.diff(stored, axis=0), axis=1).mean() < \
        0.5 * np.linalg.norm(np.diff(splat["means"], axis=0), axis=1).mean()
    g = site.reference_splat()  # as oscd_core Gaussians
    assert len(g) == len(splat["gaussian_id"]) and g.ids.dtype.is_floating_point is False

    index, attrs = site.pose_index()
    for name, value in _pose_index().items():
        np.testing.assert_array_equal(index[name], value)
    assert index["descriptors"].dtype == np.float16 and attrs == {"detector": "xfeat", "k": 4}

    info = site.info()
    assert info.name == "Bridge A" and info.created and info.completed_rounds == [0]
    assert site.view().cameras()["drone"].to_dict() == CAM.to_dict()

    rng = np.random.default_rng(2)
    masks, refined, cams, _ = _run_round(site, 1, splat, rng)
    v = site.view()
    frames = v.frames(1)
    assert frames["names"].tolist() == [f"img_{i:03d}.png" for i in range(6)]
    assert frames["localised"].tolist() == [c is not None for c in cams]
    np.testing.assert_array_equal(frames["poses"][1], cams[1].world_to_camera)
    assert np.isnan(frames["poses"][0]).all()
    np.testing.assert_array_equal(frames["intrinsics"][2], CAM.K)
    assert frames["sizes"][1].tolist() == [W, H]
    for i in range(6):
        np.testing.assert_array_equal(v.masks(1, i), masks[i])
        np.testing.assert_array_equal(v.masks(1, f"img_{i:03d}.png", "refined"), refined[i])
    assert v.cues(1, 0).dtype == np.float16
    assert v._round(1)["masks/online"].chunks == (1, H, W)
    s = v.round_summary(1)
    assert s.metrics == {"f1": 0.6, "miou": 0.45} and s.timings == {"refine_s": 1.5}


def test_time_travel(surveyed):
    site, splat0 = surveyed
    rng = np.random.default_rng(3)
    splat1, change = _local_change(rng, splat0, 0.02, 10_000)
    _run_round(site, 1, splat1, rng)
    splat2, _ = _local_change(rng, splat1, 0.02, 20_000)
    _run_round(site, 2, splat2, rng)

    assert site.completed_rounds() == [0, 1, 2]
    _assert_splat_equal(site.reference_splat(round=0, as_numpy=True), splat0)
    _assert_splat_equal(site.reference_splat(round=1, as_numpy=True), splat1)
    _assert_splat_equal(site.reference_splat(as_numpy=True), splat2)
    assert site.at(0).round_numbers() == [] and site.at(1).round_numbers() == [1]
    assert site.at(2).round_numbers() == [1, 2]
    with pytest.raises(StoreError, match="no completed round 5"):
        site.at(5)


def test_incremental_splat_write_rewrites_few_chunks(campaign):
    site = campaign.create_site("s")
    splat = _splat(20_000)
    with site.stage("reference", round=0) as tx:
        first = tx.write_splat(splat)
    assert first.relayout and first.chunks_written == 6 * 20
    changed, _ = _local_change(np.random.default_rng(4), splat, 0.02, 50_000)
    with site.stage("update", round=0) as tx:
        stats = tx.write_splat(changed)
    assert (stats.added, stats.removed, stats.modified) == (200, 200, 200) and not stats.relayout
    assert stats.chunks_written <= 6 * 4, stats  # a local 2% change touches a few of 20 chunks
    _assert_splat_equal(site.reference_splat(as_numpy=True), changed)
    # removing most Gaussians triggers a re-sort (compaction)
    small = {k: v[:5000] for k, v in changed.items()}
    with site.stage("update", round=0) as tx:
        assert tx.write_splat(small).relayout
    _assert_splat_equal(site.reference_splat(as_numpy=True), small)


# ---------------------------------------------------------------------------------------
def test_stage_exception_leaves_last_commit(surveyed):
    site, splat = surveyed
    head = site.head()
    n_commits = len(site.history())
    with pytest.raises(RuntimeError, match="boom"):
        with site.stage("update", round=0, flow_run_id="fr-x") as tx:
            tx.write_splat({k: v[:100] for k, v in splat.items()})
            tx.root.attrs.update({"junk": 1})
            raise RuntimeError("boom")
    assert site.head() == head and len(site.history()) == n_commits
    reopened = site.campaign.site("bridge")
    assert reopened.head() == head and "junk" not in reopened.view().root.attrs
    _assert_splat_equal(reopened.reference_splat(as_numpy=True), splat)
    with site.stage("note", round=0) as tx:  # the site still takes the next stage
        tx.set_site(note="ok")
    assert site.info().attrs["note"] == "ok"


def test_round_writer_failure_keeps_committed_batches(surveyed):
    site, _ = surveyed
    with pytest.raises(KeyError):
        with site.round_writer(1, (H, W), flow_run_id="fr-1", batch_frames=3) as w:
            for i in range(5):
                w.add(f"f{i}", CAM, np.ones((H, W), bool))
            raise KeyError("camera died")
    v = site.view()
    assert v.frames(1)["names"].tolist() == ["f0", "f1", "f2"]  # one batch committed, 2 frames dropped
    assert v.round_info(1).status == "running" and "detect" not in v.round_info(1).stages
    with site.round_writer(1, (H, W), flow_run_id="fr-1b", batch_frames=3, resume=True) as w:
        assert w.committed_names == ["f0", "f1", "f2"]
        w.add("f3", None, np.zeros((H, W), bool))
    assert site.view().frames(1)["names"].tolist() == ["f0", "f1", "f2", "f3"]
    with site.round_writer(1, (H, W), flow_run_id="fr-1c") as w:  # default: restart the round
        assert w.committed_names == []
        w.add("g0", CAM, np.zeros((H, W), bool))
    info = site.view().round_info(1)
    assert info.frames == 1 and info.stages == ["detect"]
    with pytest.raises(InputError, match="resize"):
        with site.round_writer(1, (H, W), resume=True) as w:
            w.add("bad", CAM, np.zeros((H + 1, W), bool))


_KILL_SCRIPT = textwrap.dedent("""
    import sys, numpy as np
    from storage import CampaignStore, StoreSettings
    site = CampaignStore(sys.argv[1], settings=StoreSettings(chunk_rows=1024)).site("bridge")
    with site.stage("detect", round=1, flow_run_id="doomed") as tx:
        tx.begin_round((64, 64))
        rng = np.random.default_rng(0)
        for i in range(100000):
            tx.append_frames([f"f{i}"], None, masks=rng.random((1, 64, 64)) > 0.5)
            if i == 20:
                open(sys.argv[2], "w").write("writing")
""")


def test_sigkill_mid_write_leaves_last_commit(surveyed, tmp_path):
    site, splat = surveyed
    head = site.head()
    history = [c.snapshot_id for c in site.history()]
    marker = tmp_path / "marker"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, site.campaign.root, str(marker)], env=env,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 40
        while not marker.exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.time() < deadline, "writer never started"
            time.sleep(0.05)
        time.sleep(0.3)  # let it write more chunks
        holder = site.lock_holder()
        assert holder and holder["pid"] == proc.pid
        with pytest.raises(StoreError, match="being written by process"):
            with site.stage("other", round=0):
                pass
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=20)
    assert proc.returncode == -signal.SIGKILL
    chunk_dir = Path(site.campaign.root) / "bridge" / "chunks"
    assert chunk_dir.is_dir()

    reopened = CampaignStore(site.campaign.root, settings=_settings()).site("bridge")
    assert reopened.head() == head
    assert [c.snapshot_id for c in reopened.history()] == history
    v = reopened.view()
    assert v.round_numbers() == [] and "rounds" not in v.root
    _assert_splat_equal(v.reference_splat(as_numpy=True), splat)
    # the dead writer's lock is gone: the site takes the next stage
    with reopened.stage("after-crash", round=0) as tx:
        tx.set_site(recovered=True)
    assert reopened.info().attrs["recovered"] is True
    reopened.collect_garbage(older_than=__import__("datetime").timedelta(0))
    _assert_splat_equal(reopened.reference_splat(as_numpy=True), splat)


# ---------------------------------------------------------------------------------------
def test_second_writer_gets_store_error(surveyed):
    site, _ = surveyed
    other = site.campaign.site("bridge")
    with site.writing(owner="flow-run-1"):
        with pytest.raises(StoreError, match=r"being written by process \d+ .*owner flow-run-1"):
            with other.stage("detect", round=1):
                pass
        with site.stage("note", round=0) as tx:  # the holder itself may write (re-entrant)
            tx.set_site(a=1)
    with other.stage("note", round=0) as tx:  # released: the other handle writes now
        tx.set_site(b=2)


def test_site_pickles_as_a_reopen(surveyed):
    import pickle

    site, splat = surveyed
    again = pickle.loads(pickle.dumps(site))
    assert again.id == "bridge" and again.head() == site.head() and not again._lock.held


def test_stale_lock_file_of_dead_process_is_taken_over(surveyed):
    site, _ = surveyed
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock = site._lock.path
    lock.write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename, "owner": "crashed"}))
    with site.stage("note", round=0) as tx:
        tx.set_site(c=3)
    assert site.info().attrs["c"] == 3


# ---------------------------------------------------------------------------------------
def test_history_queries(surveyed):
    site, splat0 = surveyed
    campaign = site.campaign
    campaign.create_site("tunnel")
    assert campaign.list_sites() == ["bridge", "tunnel"]
    with pytest.raises(StoreError, match="unknown site 'nope'.*bridge, tunnel"):
        campaign.site("nope")
    with pytest.raises(StoreError, match="already exists"):
        campaign.create_site("tunnel")

    rng = np.random.default_rng(5)
    splat1, change = _local_change(rng, splat0, 0.04, 10_000)
    masks, refined, cams, _ = _run_round(site, 1, splat1, rng)

    rounds = site.rounds()
    assert [(r.round, r.status, r.frames, r.localised, r.tag) for r in rounds] == [(1, "complete", 6, 4, "round-001")]
    assert rounds[0].stages == ["detect", "refine", "update"]

    s = site.round_summary(1)
    assert s.frames == 6 and s.localised == 4 and len(s.frame_changes) == 6
    np.testing.assert_allclose([f.online_fraction for f in s.frame_changes], masks.mean((1, 2)), rtol=1e-6)
    np.testing.assert_allclose([f.refined_fraction for f in s.frame_changes], refined.mean((1, 2)), rtol=1e-6)
    assert (s.splat.added, s.splat.removed, s.splat.modified) == (change["added"], change["removed"],
                                                                  change["modified"])
    big = s.splat.regions[0]  # the one local change is one region, boxed around it
    assert big.n_gaussians >= 0.9 * (change["added"] + change["removed"] + change["modified"])
    d = site.view().splat_diff(0, 1)
    pts = np.concatenate([d.added_means, d.removed_means, d.modified_means])
    inside = np.all((pts >= np.array(big.box_min) - 1e-6) & (pts <= np.array(big.box_max) + 1e-6), axis=1)
    assert inside.mean() >= 0.9
    assert set(d.added_ids.tolist()) == set(range(10_000, 10_000 + change["added"]))

    np.testing.assert_array_equal(site.masks(1, 3), masks[3])
    with pytest.raises(InputError, match="no frame 'zzz'"):
        site.masks(1, "zzz")

    diff = site.diff_rounds(0, 1)
    assert diff.splat.added == change["added"] and diff.frames == (0, 6)
    assert diff.metrics[1]["f1"] == 0.6

    hist = site.history()
    assert hist[0].stage == "update" and hist[0].round == 1 and hist[0].tags == ["round-001"]
    assert hist[0].flow_run_id == "fr-1" and hist[0].config_hash == "cfg"
    stages = [(c.stage, c.round) for c in hist if c.stage]
    assert ("reference", 0) in stages and ("refine", 1) in stages and ("create", None) in stages
    assert any(c.metadata.get("partial") for c in hist)  # the online batches
    with pytest.raises(StoreError, match="already complete"):
        site.complete_round(1)
    with pytest.raises(StoreError, match="next round is 2"):
        with site.round_writer(3, (H, W)):
            pass
