"""`oscd bench raster` runs end to end on a small row and writes the documented JSON."""

import json

from typer.testing import CliRunner

from flows.cli import app

KEYS = {"backend", "width", "height", "n_gaussians", "pairs", "forward_ms", "forward_backward_ms",
        "ns_per_pair", "peak_rss_mb"}


def test_bench_raster_writes_rows(tmp_path):
    out = tmp_path / "raster.json"
    res = CliRunner().invoke(app, ["bench", "raster", "--json", str(out), "--counts", "3000",
                                   "--sizes", "64x48", "--threads", "1"])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    rows = data["rows"]
    assert {r["backend"] for r in rows} == {"torch", "numba", "tiles"}
    for r in rows:
        assert KEYS <= set(r) and r["pairs"] > 0 and r["forward_backward_ms"] >= r["forward_ms"] > 0
    # every backend composites exactly the same pairs
    assert len({r["pairs"] for r in rows}) == 1
    assert "torch_vs_tiles_forward_backward" in data["speedups"][0]
    assert "numba_vs_torch_forward_backward" in data["speedups"][1]
    assert "ns/pair" in res.output
