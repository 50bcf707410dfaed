"""The static HTML report: pages and images are written for every round, the history plot
is inline SVG, and headless Chromium loads the page with all of its images."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

import campaign_helpers as ch

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory) -> Path:
    ch.prefect_harness()
    from flows.report import write_report
    from storage import CampaignStore

    root = ch.round1_store(tmp_path_factory.mktemp("report") / "store")
    out = tmp_path_factory.mktemp("report") / "html"
    site = CampaignStore(root).site(ch.SITE)
    pages = write_report(site, out)
    assert [p.name for p in pages] == ["index.html", "round_001.html"]
    (out / "localised.txt").write_text(str(site.rounds()[0].localised))
    return out


def test_svg_history_plot():
    from flows.report import svg_history

    svg = svg_history([{"round": 1, "f1": 0.5, "miou": 0.3, "loc": 1.0}, {"round": 2, "f1": 0.7, "miou": 0.4, "loc": 0.5}])
    assert svg.startswith("<svg") and svg.count("<polyline") == 3 and svg.count("<circle") == 6


def test_report_pages_and_images(report_dir):
    page = (report_dir / "round_001.html").read_text()
    srcs = re.findall(r'<img src="([^"]+)"', page)
    localised = int((report_dir / "localised.txt").read_text())
    # 6 frames × (image, cue, online mask, refined mask, ground truth) + a render per localised frame,
    # + the scene update's held-out frame: the real one and its render from the updated scene
    assert len(srcs) == 30 + localised + 2
    assert all((report_dir / s).is_file() for s in srcs)
    assert "<svg" in page and "F1" in page and "Timings" in page and "Scene update" in page
    assert sum("_render.png" in s for s in srcs) == localised
    assert sum("_heldout_" in s for s in srcs) == 2 and "held-out frame" in page


@pytest.mark.skipif(CHROMIUM is None, reason="headless check needs Debian `chromium` (apt-get install -y chromium)")
def test_report_loads_in_headless_chromium(report_dir, tmp_path):
    page = report_dir / "round_001.html"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
           f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000", "--dump-dom", page.as_uri()]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    m = re.search(r'data-images-loaded="(\d+)/(\d+)"', p.stdout)
    assert m, p.stdout[:2000]
    loaded, total = int(m.group(1)), int(m.group(2))
    assert total >= 30 and loaded == total
    shot = tmp_path / "page.png"
    p = subprocess.run([*cmd[:-2], "--window-size=1400,900", f"--screenshot={shot}", page.as_uri()],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and shot.stat().st_size > 10_000
