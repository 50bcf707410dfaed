"""The site viewer and the splat exports (issue 15): the viewer highlights exactly the round's
changed ids, exports carry the highlight, and `oscd view` draws the splat in headless
Chromium (WebGL in software), its changed Gaussians visible in magenta."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from flows.viewer import HIGHLIGHT_RGB, changed_ids, export_site, highlighted_gaussians, viser_arrays
from oscd_core.camera import Camera
from oscd_core.errors import InputError
from oscd_core.gaussians import rgb_to_sh
from oscd_core.splat_format import decode_splat
from storage import CampaignStore
from storage.schema import numpy_to_gaussians

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
SITE = "yard"
ADDED = np.arange(10_000, 10_300)  # a box appears in round 1
MODIFIED = np.arange(100, 130)  # … 30 ground Gaussians change colour, 20 are removed
REMOVED = np.arange(200, 220)


def _flat(means, rgb, scale, first_id):
    n = len(means)
    return {"means": np.asarray(means, np.float32), "scales": np.full((n, 3), np.log(scale), np.float32),
            "quats": np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)), "opacities": np.full(n, 3.0, np.float32),
            "sh": rgb_to_sh(torch.tensor(np.broadcast_to(rgb, (n, 3)), dtype=torch.float32)).numpy()[:, None],
            "gaussian_id": np.arange(first_id, first_id + n, dtype=np.int64)}


def _ground() -> dict[str, np.ndarray]:
    """A 4 m × 4 m checkerboard of 40×40 Gaussians at z = 0."""
    x, y = np.meshgrid(*[np.linspace(-2, 2, 40)] * 2)
    tile = ((x > 0) ^ (y > 0)).ravel()[:, None]
    rgb = np.where(tile, [0.3, 0.6, 0.3], [0.5, 0.5, 0.45])
    return _flat(np.stack([x.ravel(), y.ravel(), 0 * x.ravel()], 1), rgb, 0.06, 0)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """Survey (round 0) + round 1 that adds a box, recolours 30 and removes 20 Gaussians."""
    root = tmp_path_factory.mktemp("viewer") / "store"
    site = CampaignStore(root).create_site(SITE)
    s0 = _ground()
    with site.stage("reference", round=0, complete_round=True) as tx:
        tx.write_reference(s0, pose_index={"points": np.zeros((1, 3))})
    rng = np.random.default_rng(0)
    box = _flat(rng.random((len(ADDED), 3)) * [0.5, 0.5, 0.6] + [0.55, 0.55, 0.0], [0.8, 0.2, 0.1], 0.05, ADDED[0])
    s1 = {k: v.copy() for k, v in s0.items()}
    s1["sh"][MODIFIED] += 0.5
    keep = ~np.isin(s1["gaussian_id"], REMOVED)
    s1 = {k: np.concatenate([v[keep], box[k]]) for k, v in s1.items()}
    cam = Camera.look_at([3, -3, 3], [0, 0, 0], [0, 0, 1], 40, 40, 16, 12, 32, 24)
    with site.round_writer(1, (24, 32)) as w:
        w.add("f0.png", cam, np.zeros((24, 32), bool))
    with site.stage("update", round=1, complete_round=True) as tx:
        tx.write_splat(s1)
    return root


# ---------------------------------------------------------------------------------------
# viewer arrays and export
# ---------------------------------------------------------------------------------------
def test_viewer_highlights_exactly_the_changed_ids(store):
    site = CampaignStore(store).site(SITE)
    changed = changed_ids(site, 1)
    np.testing.assert_array_equal(changed, np.union1d(ADDED, MODIFIED))  # removed ones are gone, not shown
    assert len(changed_ids(site, 0)) == 0
    arrays = site.reference_splat(round=1, as_numpy=True)
    a = viser_arrays(arrays, changed)
    n = len(arrays["means"])
    assert a["centers"].shape == (n, 3) and a["covariances"].shape == (n, 3, 3) and a["opacities"].shape == (n, 1)
    assert set(arrays["gaussian_id"][a["highlighted"]].tolist()) == set(changed.tolist())
    magenta = np.all(a["rgbs"] == np.float32(HIGHLIGHT_RGB), axis=1)
    np.testing.assert_array_equal(magenta, a["highlighted"])
    np.testing.assert_allclose(a["covariances"][0], np.eye(3) * 0.06 ** 2, rtol=1e-5)
    assert not viser_arrays(arrays)["highlighted"].any()


def test_export_splat_and_ply_with_highlighted_changes(store, tmp_path):
    site = CampaignStore(store).site(SITE)
    msg = export_site(site, tmp_path / "r1.splat", round=1, highlight_changes=True)
    assert "1880 Gaussians" in msg and "330 changed" in msg
    out = decode_splat((tmp_path / "r1.splat").read_bytes())
    assert np.all(out["rgb"] == np.array(HIGHLIGHT_RGB, np.float32), axis=1).sum() == 330
    export_site(site, tmp_path / "r0.ply", round=0)
    from oscd_core.gaussians import Gaussians

    g = Gaussians.load_ply(tmp_path / "r0.ply")
    assert len(g) == 1600
    h = highlighted_gaussians(g, np.array([0, 1]))
    assert torch.allclose(h.sh[:2, 0] * 0.28209479177387814 + 0.5, torch.tensor([HIGHLIGHT_RGB] * 2))
    assert torch.equal(h.sh[2:], g.sh[2:])
    with pytest.raises(InputError, match="--format"):
        export_site(site, tmp_path / "r1.obj")


def test_round_selector_switches_the_scene_and_its_highlight(store):
    from flows.viewer import SiteViewer

    viewer = SiteViewer(CampaignStore(store).site(SITE), port=_free_port())
    try:
        assert viewer.round == 1 and viewer.selector.options == ("0", "1")
        assert viewer.url.startswith("http://localhost:")
        assert "330 changed" in viewer.caption.content
        a = viewer.show(0)
        assert len(a["centers"]) == 1600 and not a["highlighted"].any() and viewer.round == 0
        viewer.highlight.value = False  # its callback redraws the selected round without highlight
        assert not viewer.show(1)["highlighted"].any()
    finally:
        viewer.stop()


def test_oscd_export_command(store, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    run = [sys.executable, "-m", "flows.cli", "export", SITE, "--store", str(store)]
    p = subprocess.run([*run, str(tmp_path / "site"), "--format", "splat", "--highlight-changes"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "after round 1, 330 changed since round 0" in p.stdout, p.stderr
    assert (tmp_path / "site").stat().st_size == 32 * 1880
    p = subprocess.run([*run, str(tmp_path / "site.ply"), "--ply", str(tmp_path / "b.ply")], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.strip().startswith("error: give the output file once"), p.stderr


# ---------------------------------------------------------------------------------------
# `oscd view` in headless Chromium
# ---------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_line(proc: subprocess.Popen, needle: str, timeout: float) -> str:
    """The first stdout line of `proc` containing `needle` (the viewer prints its URL)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if needle in line:
            return line
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"no line with {needle!r} (exit {proc.poll()}): {proc.stderr.read()[-2000:]}")


class _DevTools:
    """Just enough of the Chrome DevTools protocol on the browser's page: evaluate, screenshot.
    The page target can be swapped while a navigation commits: then it attaches again."""

    def __init__(self, port: int, timeout: float = 30):
        self.port, self.timeout, self.n, self.ws = port, timeout, 0, None
        self._attach()

    def _attach(self) -> None:
        from websockets.sync.client import connect

        deadline = time.monotonic() + self.timeout
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError("Chromium's DevTools endpoint did not come up")
            time.sleep(0.2)
        if self.ws is not None:
            self.ws.close()
        self.ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=self.timeout)

    def call(self, method: str, **params) -> dict:
        for attempt in range(3):
            self.n += 1
            self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
            while True:
                msg = json.loads(self.ws.recv(timeout=60))
                if msg.get("id") == self.n:
                    break
            if "error" not in msg:
                return msg.get("result", {})
            if "Not attached" not in str(msg["error"]) or attempt == 2:
                raise AssertionError(f"{method}: {msg['error']}")
            time.sleep(0.3)
            self._attach()

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")

    def screenshot(self) -> np.ndarray:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        return np.asarray(Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB"))


def _magenta_pixels(img: np.ndarray) -> int:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(np.count_nonzero((r > 200) & (b > 200) & (g < 80)))


@pytest.mark.skipif(CHROMIUM is None, reason="headless check needs Debian `chromium` (apt-get install -y chromium)")
def test_oscd_view_draws_the_splat_in_headless_chromium(store, tmp_path):
    port, devtools_port = _free_port(), _free_port()
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    viewer = subprocess.Popen([sys.executable, "-m", "flows.cli", "view", SITE, "--round", "1", "--port", str(port),
                               "--store", str(store)], cwd=REPO, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    browser = None
    try:
        line = _wait_for_line(viewer, "http://", timeout=60)
        url = line.split("http://", 1)[1].split()[0]
        browser = subprocess.Popen([CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader",
                                    "--enable-unsafe-swiftshader", "--disable-dev-shm-usage", "--no-first-run",
                                    "--disable-background-networking", "--disable-component-update",
                                    "--disable-sync", "--window-size=1000,700", "--remote-allow-origins=*",
                                    f"--remote-debugging-port={devtools_port}",
                                    f"--user-data-dir={tmp_path / 'profile'}", f"http://{url}"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        tools = _DevTools(devtools_port)
        t0, shot, seen, drawn_ms, shots = time.monotonic(), None, 0, None, []
        while time.monotonic() - t0 < 40:
            before = tools.evaluate("performance.now()")
            shot = tools.screenshot()
            shots.append(before)
            seen = _magenta_pixels(shot)
            if seen > 200:  # the page's clock: ms since its navigation started
                drawn_ms = tools.evaluate("performance.now()")
                break
            time.sleep(0.2)
        Image.fromarray(shot).save(tmp_path / "viewer.png")
        assert drawn_ms is not None, f"no highlighted splats drawn in 40 s; screenshot {tmp_path / 'viewer.png'}"
        load_ms = tools.evaluate("performance.getEntriesByType('navigation')[0].loadEventEnd")
        not_yet = shots[-2] if len(shots) > 1 else 0.0  # the last screenshot without the splat began then
        print(f"viewer in headless Chromium: page loaded {load_ms / 1000:.2f} s, splat with its changes drawn "
              f"between {not_yet / 1000:.2f} and {drawn_ms / 1000:.2f} s after navigation "
              f"({len(shots)} screenshots, {seen} magenta px)")
        assert tools.evaluate("document.querySelectorAll('canvas').length") >= 1
        assert shot.reshape(-1, 3).std(0).max() > 20  # not a blank page
        assert len(np.unique(shot.reshape(-1, 3)[::17], axis=0)) > 50
    finally:
        for p in (browser, viewer):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
