"""The campaign CLI: happy paths on the tiny site (round run, history, round show, export,
retry) and every user error a new user would hit — each is one line on stderr, a
non-zero exit, no traceback and no new commit."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

import campaign_helpers as ch
from campaign_helpers import oscd

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", autouse=True)
def _prefect():
    ch.prefect_harness()


def assert_user_error(code: int, err: str, *needles: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert code == 2, err
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]


def _n_commits(root: Path) -> int:
    from storage import CampaignStore

    return len(CampaignStore(root).site(ch.SITE).history())


# ---------------------------------------------------------------------------------------
# user errors
# ---------------------------------------------------------------------------------------
@pytest.fixture
def store(tmp_path) -> Path:
    return ch.surveyed_store(tmp_path / "store")


def _frames_copy(tmp_path: Path) -> Path:
    images, _ = ch.round_dirs(1)
    dst = tmp_path / "frames"
    shutil.copytree(images, dst)
    return dst


def test_round_run_user_errors(store, tmp_path, capsys):
    before = _n_commits(store)
    base = ["round", "run", ch.SITE, "--store", str(store), "--images"]

    code, _, err = oscd(*base, str(tmp_path / "nowhere"), capsys=capsys)
    assert_user_error(code, err, "frame folder not found")

    (tmp_path / "empty").mkdir()
    code, _, err = oscd(*base, str(tmp_path / "empty"), capsys=capsys)
    assert_user_error(code, err, "no images")

    frames = _frames_copy(tmp_path)
    victim = sorted(frames.iterdir())[2]
    victim.write_bytes(victim.read_bytes()[:200])                       # truncated
    code, _, err = oscd(*base, str(frames), capsys=capsys)
    assert_user_error(code, err, "cannot read image", victim.name)

    victim.write_bytes(b"this is not an image")                          # corrupt
    code, _, err = oscd(*base, str(frames), capsys=capsys)
    assert_user_error(code, err, "cannot read image")

    big = cv2.resize(cv2.imread(str(ch.round_dirs(1)[0] / victim.name)), (320, 240))
    cv2.imwrite(str(victim), big)                                        # another size
    code, _, err = oscd(*base, str(frames), capsys=capsys)
    assert_user_error(code, err, "320x240", "160x120")

    code, _, err = oscd("round", "run", "no-such-site", "--store", str(store), "--images", str(frames),
                        capsys=capsys)
    assert_user_error(code, err, "unknown site 'no-such-site'", ch.SITE)
    assert _n_commits(store) == before


def test_second_concurrent_round_is_refused(store, capsys):
    from storage import CampaignStore

    images, _ = ch.round_dirs(1)
    site = CampaignStore(store).site(ch.SITE)
    before = len(site.history())
    with site.writing(owner="round-in-progress"):
        code, _, err = oscd("round", "run", ch.SITE, "--store", str(store), "--images", str(images), capsys=capsys)
    assert_user_error(code, err, "is being written by", "round-in-progress")
    assert len(site.history()) == before


def test_site_create_user_errors(tmp_path, capsys):
    root = tmp_path / "campaign"
    code, _, err = oscd("site", "create", "s1", "--store", str(root), "--images", str(tmp_path / "missing"),
                        capsys=capsys)
    assert_user_error(code, err, "not found")
    code, _, err = oscd("site", "create", "bad name!", "--store", str(root), "--images", str(tmp_path),
                        capsys=capsys)
    assert_user_error(code, err, "invalid site name")
    store = ch.surveyed_store(tmp_path / "store")
    code, _, err = oscd("site", "create", ch.SITE, "--store", str(store),
                        "--images", str(ch.tiny_site() / "reference_scene" / "images"), capsys=capsys)
    assert_user_error(code, err, "already exists")


def test_read_command_errors(store, tmp_path, capsys):
    code, _, err = oscd("round", "show", ch.SITE, "7", "--store", str(store), capsys=capsys)
    assert_user_error(code, err, "no round 7")
    code, _, err = oscd("history", "ghost", "--store", str(store), capsys=capsys)
    assert_user_error(code, err, "unknown site")
    code, _, err = oscd("retry", "not-a-uuid", "--store", str(store), capsys=capsys)
    assert_user_error(code, err, "not a flow-run id")
    code, _, err = oscd("export", ch.SITE, "--round", "3", "--ply", str(tmp_path / "x.ply"), "--store", str(store),
                        capsys=capsys)
    assert_user_error(code, err, "no completed round 3")


def test_set_option_errors_and_overrides(tmp_path, capsys):
    from flows.commands.detect import change_config

    code, _, err = oscd("bench", "detect", "--json", str(tmp_path / "b.json"), "--set", "cues.bogus=1", capsys=capsys)
    assert_user_error(code, err, "unknown setting")
    code, _, err = oscd("bench", "detect", "--json", str(tmp_path / "b.json"), "--set", "cues.pixel_cue=rainbow",
                        capsys=capsys)
    assert_user_error(code, err, "pixel_cue")
    code, _, err = oscd("bench", "detect", "--json", str(tmp_path / "b.json"), "--set", "cues.pixel_cue",
                        capsys=capsys)
    assert_user_error(code, err, "KEY=VALUE")
    assert not (tmp_path / "b.json").exists()
    cfg = change_config("cpu", ["cues.pixel_cue=l1_dssim", "cues.feature_upsample=1"])
    assert cfg.cues.pixel_cue == "l1_dssim" and cfg.cues.feature_upsample == 1.0
    paper = change_config("paper", None)
    assert paper.cues.pixel_normaliser() == (1.0, 0.0)      # the paper's cue keeps plain min–max
    code, _, err = oscd("detect", str(tmp_path), "--out", str(tmp_path / "o"), "--set", "fusion.mask_rule=vote",
                        capsys=capsys)
    assert_user_error(code, err, "mask_rule")
    assert not (tmp_path / "o").exists()
    code, _, err = oscd("bench", "campaign", "--json", str(tmp_path / "c.json"), "--out", str(tmp_path / "camp"),
                        "--set", "global_iterationz=450", capsys=capsys)
    assert_user_error(code, err, "global_iterationz")
    assert not (tmp_path / "camp").exists() and not (tmp_path / "c.json").exists()   # failed before any site
    code, _, err = oscd("bench", "campaign", "--json", str(tmp_path / "c.json"), "--out", str(tmp_path / "camp"),
                        "--detect-set", "fusion.value_sh_degree=7", capsys=capsys)
    assert_user_error(code, err, "value_sh_degree")
    assert not (tmp_path / "camp").exists() and not (tmp_path / "c.json").exists()


@pytest.mark.parametrize("args, needle", [
    (("bogus",), "No such command 'bogus'"),
    (("detect", "--bogus"), "No such option: --bogus"),
    (("history",), "Missing argument 'site'"),
    (("round", "show", "s1"), "Missing argument"),
])
def test_usage_errors_are_one_line_and_exit_2(args, needle, capsys):
    code, _, err = oscd(*args, capsys=capsys)
    assert_user_error(code, err, needle)


def test_version(capsys):
    code, out, _ = oscd("--version", capsys=capsys)
    assert code == 0 and out.startswith("oscd ")


def test_user_error_in_a_fresh_process_has_no_traceback(tmp_path):
    env = {**os.environ, "OSCD_STORE": str(tmp_path / "campaign")}
    p = subprocess.run([sys.executable, "-m", "flows.cli", "history", "nowhere"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        f"error: unknown site 'nowhere' in {tmp_path / 'campaign'} (this campaign has no sites yet); "
        "create it first (oscd site create)"]


def test_campaign_environment_holds_when_prefect_was_imported_first(tmp_path):
    """`oscd bench campaign` imported Prefect (through `tasks`) before it prepared the campaign's
    environment, so Prefect kept its defaults: a 20 s ephemeral-server start-up timeout, under
    which a loaded machine failed the survey, and the user's PREFECT_HOME instead of the campaign's."""
    code = ("import tasks\n"                                   # loads Prefect and its settings
            "from flows.commands.campaign import prefect_env\n"
            f"prefect_env({str(tmp_path / 'camp')!r})\n"
            "from prefect.settings import PREFECT_HOME, PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS as T\n"
            "print(PREFECT_HOME.value(), T.value())\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env["HOME"] = str(tmp_path / "home")
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    from storage.urls import local_state_dir

    home, timeout = p.stdout.split()[-2:]
    assert Path(home) == local_state_dir(str(tmp_path / "camp")) / ".prefect"
    assert float(timeout) == 180


# ---------------------------------------------------------------------------------------
# happy paths
# ---------------------------------------------------------------------------------------
def test_round_run_history_show_export(tmp_path, capsys):
    root = ch.round1_store(tmp_path / "store")
    images, gt = ch.round_dirs(2)
    code, out, err = oscd("round", "run", ch.SITE, "--store", str(root), "--images", str(images),
                          "--refine-steps", str(ch.REFINE_STEPS), "--change", "cpu", "--no-update", capsys=capsys)
    # the default cpu preset may localise fewer tiny frames than the tests' settings: any outcome is a round
    assert code == 0, err
    assert f"site {ch.SITE}: round 2 committed (6 frames" in out and "F1" in out and "tag round-002" in out
    assert "scene update" not in out

    code, out, _ = oscd("history", ch.SITE, "--store", str(root), capsys=capsys)
    assert code == 0 and "round" in out.splitlines()[1]
    assert [ln.split()[0] for ln in out.splitlines()[2:4]] == ["1", "2"]
    assert "added" in out.splitlines()[1] and out.splitlines()[3].split()[6:9] == ["-", "-", "-"]   # --no-update
    code, out, _ = oscd("history", ch.SITE, "--json", "--store", str(root), capsys=capsys)
    doc = json.loads(out)
    assert [r["round"] for r in doc["rounds"]] == [1, 2] and doc["rounds"][0]["f1"] is not None
    assert doc["commits"][0]["tags"] == ["round-002"]

    code, out, _ = oscd("round", "show", ch.SITE, "1", "--json", "--store", str(root), capsys=capsys)
    shown = json.loads(out)
    assert shown["round"] == 1 and shown["frames"] == 6 and "f1" in shown["metrics"]
    assert shown["stages"] == ["detect", "refine", "update"] and shown["metrics"]["update"]["added"] > 0
    code, out, _ = oscd("round", "show", ch.SITE, "1", "--store", str(root), capsys=capsys)
    assert code == 0 and "inf_0000" in out and "scene update: −" in out and "held-out" in out
    code, out, _ = oscd("round", "show", ch.SITE, "2", "--store", str(root), capsys=capsys)
    assert "scene update: not run" in out

    ply = tmp_path / "scene.ply"
    code, out, _ = oscd("export", ch.SITE, "--round", "1", "--ply", str(ply), "--store", str(root), capsys=capsys)
    assert code == 0 and ply.stat().st_size > 1000
    from oscd_core.gaussians import Gaussians
    from storage import CampaignStore

    site = CampaignStore(root).site(ch.SITE)
    exported = Gaussians.load_ply(ply)
    assert len(exported) == len(site.reference_splat(round=1)) != len(site.reference_splat(round=0))
    assert set(exported.ids.tolist()) == set(site.reference_splat(round=1).ids.tolist())   # the site as round 1 left it


def test_site_create_runs_the_survey_and_reuses_cached_stages(tmp_path, capsys):
    """`oscd site create` end to end; its 3DGS and pose index come from Prefect's cache
    (the session's survey trained on the same images with the same settings)."""
    from storage import CampaignStore
    from tasks import steps

    ch.surveyed_store(tmp_path / "other")           # make sure the session's survey ran
    calls = []
    real = steps.train_reference_scene
    steps.train_reference_scene = lambda *a, **k: calls.append(1) or real(*a, **k)
    try:
        root = tmp_path / "campaign"
        ref = ch.tiny_site() / "reference_scene"
        code, out, err = oscd("site", "create", "s2", "--store", str(root), "--images", str(ref / "images"),
                              "--colmap", str(ref / "sparse_gt"), "--train", ch.TRAIN["preset"],
                              *[a for k, v in ch.TRAIN.items() if k != "preset" for a in ("--set", f"{k}={v}")],
                              capsys=capsys)
    finally:
        steps.train_reference_scene = real
    assert code == 0, err
    assert "site s2: reference survey committed (12 images" in out
    assert calls == []                                   # training came from the cache
    assert CampaignStore(root).site("s2").completed_rounds() == [0]


def test_serve_dry_run_builds_cron_deployments(tmp_path, capsys):
    root = ch.surveyed_store(tmp_path / "store")
    code, out, err = oscd("serve", "--site", ch.SITE, "--cron", "0 6 * * 1", "--images", str(tmp_path / "drop"),
                          "--dry-run", "--store", str(root), capsys=capsys)
    assert code == 0, err
    assert f"deployment round-{ch.SITE}" in out and "0 6 * * 1" in out
    code, _, err = oscd("serve", "--site", "ghost", "--cron", "0 6 * * 1", "--images", str(tmp_path),
                        "--dry-run", "--store", str(root), capsys=capsys)
    assert_user_error(code, err, "unknown site")
