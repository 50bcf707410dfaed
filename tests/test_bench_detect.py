"""`oscd bench detect` runs end to end on the tiny site (short schedules) and writes the
JSON issue 5 documents: per-scene and mean scores of every method, FPS, the per-module
breakdown, the fusion speedup, the n_iter sweep, and the sequential and pipelined online
loops on the same frames."""

import json

import pytest
from typer.testing import CliRunner

from flows.cli import app

METHODS = ("online", "refined", "offline")
BASELINES = ("mv3dcd", "pairwise", "nearest")
MODULES = {"descriptors", "retrieval", "pose", "render", "cues", "fusion", "mask"}


@pytest.fixture(scope="module")
def bench_cache(tmp_path_factory):
    """One --cache for both benches: the tiny site's reference (same train settings) is
    trained once for the module; the long round's generated site goes in it too."""
    return tmp_path_factory.mktemp("bench-cache")


def _scores_ok(s: dict) -> bool:
    return {"miou", "f1"} <= set(s) and all(0.0 <= s[k] <= 1.0 for k in ("miou", "f1"))


@pytest.mark.slow
def test_bench_detect_writes_the_documented_json(tmp_path, bench_cache):
    from oscd_core.synthetic import cached_site

    site = cached_site("tiny", 1)
    out = tmp_path / "detect.json"
    res = CliRunner().invoke(app, ["bench", "detect", "--scene", str(site), "--json", str(out),
                                   "--cache", str(bench_cache), "--train-preset", "test",
                                   "--train-iters", "120", "--refine-steps", "40", "--offline-steps", "40",
                                   "--speed-steps", "2"])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    scene = data["scenes"][site.name]
    for block in (scene, data["mean"]):
        assert all(_scores_ok(block[m]) for m in METHODS)
        assert all(_scores_ok(block["baselines"][b]) for b in BASELINES)
        assert all(_scores_ok(block["variants"][v]) for v in ("online_fused", "refined_fused"))   # the paper's rule
        assert all(_scores_ok(block["paper"][k]) for k in ("online", "refined"))   # the paper preset, same poses
        assert all(0.0 <= v <= 1.0 for v in block["paper"]["flagged_fraction"].values())
        assert set(block["breakdown_ms"]) == MODULES and block["breakdown_ms"]["render"] > 0
        assert set(block["sweep"]) == {"2", "4", "8", "16", "32"}
        assert all(v["fps"] > 0 and 0 <= v["f1"] <= 1 for v in block["sweep"].values())
        assert set(block["flagged_fraction"]) == {"online", "refined"}
        assert all(0.0 <= v <= 1.0 for v in block["flagged_fraction"].values())
    assert scene["localised"] >= scene["frames"] - 1 and data["fps"] > 0
    # the per-frame budget: peak RSS and the bytes of a kept view (cue + W + Wᵀ)
    assert data["memory"]["peak_rss_bytes"] > 0 and data["memory"]["bytes_per_view"] > 0
    assert scene["memory"]["views"] == scene["localised"] and scene["memory"]["nnz_per_view"] > 0
    # the sparse and the autograd fusion paths ran the same steps with the same losses
    assert scene["fusion_ms_per_step"]["max_loss_diff"] < 1e-3 and data["fusion_speedup"] > 1
    assert data["settings"]["n_scenes"] == 1
    assert data["settings"]["change_config"]["cues"]["pixel_floor"] == 0.3     # the resolved preset is recorded
    assert "mIoU / F1 per method" in res.output and "sweep n_iter" in res.output
    # both online loops on the same frames: wall-clock FPS of each, their ratio, identical masks
    loops = scene["loops"]
    for name in ("sequential", "pipelined"):
        assert loops[name]["fps"] > 0 and set(loops[name]["breakdown_ms"]) == MODULES
        assert _scores_ok(loops[name]["online"]) and loops[name]["cpu_ms_per_frame"] > 0
    assert loops["masks_identical"] and loops["sequential"]["online"] == loops["pipelined"]["online"]
    assert scene["fps"] == loops["pipelined"]["fps"] and scene["pipeline_speedup"] == loops["speedup"]
    assert data["loops"]["masks_identical"] and data["loops"]["pipelined"]["fps_median"] > 0
    assert "online loop" in res.output


@pytest.mark.slow
def test_bench_detect_long_round(tmp_path, bench_cache):
    """`--long N`: the tiny site's round, then N frames along its path with the same changes
    (generated), views spilled beyond `fusion.hot_views`: RSS, first/last FPS, F1 of both."""
    from oscd_core.synthetic import cached_site, load_manifest

    site = cached_site("tiny", 1)
    out = tmp_path / "long.json"
    res = CliRunner().invoke(app, ["bench", "detect", "--scene", str(site), "--json", str(out), "--long", "9",
                                   "--window", "3", "--cache", str(bench_cache), "--train-preset", "test",
                                   "--train-iters", "120", "--refine-steps", "20", "--set", "fusion.hot_views=2",
                                   "--set", "fusion.n_iter=4"])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())["scenes"][site.name]
    long_site = bench_cache / "long" / f"{site.name}_n9"
    m, m0 = load_manifest(long_site), load_manifest(site)
    assert len(m["rounds"][0]["views"]) == 9 and m["inference_views"] == 9
    assert [c["object_id"] for c in m["changes"]] == [c["object_id"] for c in m0["changes"]]
    assert r["short"]["frames"] == len(m0["rounds"][0]["views"]) and r["long"]["frames"] == 9
    lg = r["long"]
    assert lg["fps_first"] > 0 and lg["fps_last"] > 0 and r["peak_rss_bytes"] > 0
    # the control: both windows again as rounds of their own
    assert set(r["fps_fresh_windows"]) == {"first", "last"} and min(r["fps_fresh_windows"].values()) > 0
    assert lg["clock_ms_first"] > 0 and lg["clock_ms_last"] > 0
    assert r["fps_growth"] == pytest.approx(r["fps_last_over_first"] * r["clock_last_over_first"] / r["fps_view_ratio"])
    assert lg["memory"]["hot_views"] <= 2 and lg["memory"]["spilled_bytes"] > 0
    assert lg["memory"]["bytes_per_view"] > 0 and set(lg["breakdown_ms"]) == MODULES
    assert all(_scores_ok(lg[k]) and _scores_ok(r["short"][k]) for k in ("online", "refined"))
    assert "peak RSS" in res.output
