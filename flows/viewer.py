"""`oscd view`: a site's splat in the browser, a round's changed Gaussians highlighted (issue 15).

viser renders Gaussian splats with WebGL in the browser, so it works from a CPU machine.
The pure functions turn stored splat arrays (storage's names: means, scales = log-scales,
quats, opacities = logits, sh, gaussian_id) into viser's arrays; `serve_site` sets up the
server with a round selector. "Changed in round k" = ids added in k or whose parameters
differ from round k-1 (storage's `splat_diff`); round 0 (the survey) changes nothing.
"""

from __future__ import annotations

import logging
import threading
from typing import Mapping

import numpy as np
import torch

from oscd_core.errors import InputError, OscdError, StoreError
from oscd_core.gaussians import C0, Gaussians, rgb_to_sh
from storage.schema import numpy_to_gaussians

log = logging.getLogger(__name__)

HIGHLIGHT_RGB = (1.0, 0.0, 1.0)  # magenta: rare in inspected scenes, easy to see and to test for


# ---------------------------------------------------------------------------------------
# pure functions
# ---------------------------------------------------------------------------------------
def latest_round(site) -> int:
    done = site.completed_rounds()
    if not done:
        raise StoreError(f"site {site.id!r} has no completed round yet; run the reference survey first")
    return done[-1]


def changed_ids(site, round: int) -> np.ndarray:
    """Sorted ids of the Gaussians added in `round` or whose parameters differ from round-1."""
    if round == 0:
        return np.zeros(0, np.int64)
    d = site.view().splat_diff(round - 1, round)
    return np.union1d(d.added_ids, d.modified_ids).astype(np.int64)


def highlight_mask(ids: np.ndarray, highlight: np.ndarray | None) -> np.ndarray:
    return np.zeros(len(ids), bool) if highlight is None else np.isin(ids, highlight)


def splat_colours(arrays: Mapping[str, np.ndarray], highlight: np.ndarray | None = None,
                  rgb=HIGHLIGHT_RGB) -> np.ndarray:
    """N×3 colours in [0, 1]: the degree-0 SH colour, `rgb` for the ids in `highlight`."""
    colours = np.clip(arrays["sh"][:, 0] * C0 + 0.5, 0.0, 1.0).astype(np.float32)
    colours[highlight_mask(arrays["gaussian_id"], highlight)] = rgb
    return colours


def viser_arrays(arrays: Mapping[str, np.ndarray], highlight: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """What `viser.SceneApi.add_gaussian_splats` takes: centers N×3, covariances N×3×3,
    rgbs N×3, opacities N×1; plus `highlighted` (N bool) for the caption and the tests."""
    g = numpy_to_gaussians(arrays)
    with torch.no_grad():
        cov = g.covariances().numpy()
        alpha = g.opacities.numpy()[:, None]
    return {"centers": np.ascontiguousarray(arrays["means"], np.float32), "covariances": cov.astype(np.float32),
            "rgbs": splat_colours(arrays, highlight), "opacities": alpha.astype(np.float32),
            "highlighted": highlight_mask(arrays["gaussian_id"], highlight)}


def highlighted_gaussians(g: Gaussians, highlight: np.ndarray, rgb=HIGHLIGHT_RGB) -> Gaussians:
    """A copy of `g` whose Gaussians in `highlight` have the flat colour `rgb` (for export)."""
    sel = torch.from_numpy(highlight_mask(g.ids.numpy(), highlight))
    sh = g.sh.detach().clone()
    sh[sel] = 0.0
    sh[sel, 0] = rgb_to_sh(torch.tensor(rgb, dtype=sh.dtype))
    return Gaussians(g.means, g.log_scales, g.quats, g.opacity_logits, sh, g.ids)


def overview_camera(means: np.ndarray, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a camera that sees the bulk of the points (5–95 % box) from
    above one corner; oscd's scenes are +z up."""
    lo, hi = np.percentile(means, 5, axis=0), np.percentile(means, 95, axis=0)
    centre, extent = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) or 1.0
    up = np.asarray(up, np.float64)
    direction = np.array([1.0, -1.0, 0.0]) + up * 1.2
    return centre + direction / np.linalg.norm(direction) * extent, centre


# ---------------------------------------------------------------------------------------
# the server
# ---------------------------------------------------------------------------------------
class SiteViewer:
    """A viser server showing one site; `show(k)` switches the round (the GUI calls it)."""

    def __init__(self, site, round: int | None = None, host: str = "127.0.0.1", port: int = 8080):
        try:
            import viser
        except ImportError as exc:  # an optional dependency
            raise OscdError("`oscd view` needs viser: pip install 'oscd[viewer]' (or 'viser>=1.1,<2')") from exc
        self.site = site
        self.rounds = site.completed_rounds()
        first = latest_round(site) if round is None else round
        if first not in self.rounds:
            raise StoreError(f"site {site.id!r} has no completed round {first}; completed rounds: {self.rounds}")
        self._lock = threading.Lock()
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+z")
        self.selector = self.server.gui.add_dropdown("round", [str(k) for k in self.rounds], initial_value=str(first))
        self.highlight = self.server.gui.add_checkbox("highlight changes", initial_value=True)
        self.caption = self.server.gui.add_markdown("")
        self.selector.on_update(lambda _: self.show(int(self.selector.value)))
        self.highlight.on_update(lambda _: self.show(int(self.selector.value)))
        self.round = None
        self.show(first, move_camera=True)

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'localhost' if host in ('0.0.0.0', '127.0.0.1') else host}:{self.server.get_port()}"

    def show(self, round: int, move_camera: bool = False) -> dict[str, np.ndarray]:
        with self._lock:
            arrays = self.site.reference_splat(round=round, as_numpy=True)
            changed = changed_ids(self.site, round) if self.highlight.value else None
            a = viser_arrays(arrays, changed)
            self.server.scene.add_gaussian_splats("/splat", centers=a["centers"], covariances=a["covariances"],
                                                  rgbs=a["rgbs"], opacities=a["opacities"])
            n_changed = int(a["highlighted"].sum())
            self.caption.content = (f"**site {self.site.id}, round {round}**: {len(a['centers'])} Gaussians, "
                                    f"{n_changed} changed since round {max(round - 1, 0)}"
                                    + (" (magenta)" if n_changed else ""))
            if move_camera and len(a["centers"]):
                position, look_at = overview_camera(a["centers"])
                self.server.initial_camera.position = position
                self.server.initial_camera.look_at = look_at
                self.server.initial_camera.up = (0.0, 0.0, 1.0)
            self.round = round
            log.info("viewer: round %d, %d Gaussians, %d changed", round, len(a["centers"]), n_changed)
            return a

    def stop(self) -> None:
        self.server.stop()


# ---------------------------------------------------------------------------------------
# export (`oscd export --format ply|splat [--highlight-changes]`)
# ---------------------------------------------------------------------------------------
EXPORT_FORMATS = ("ply", "splat")


def export_format(path, fmt: str | None) -> str:
    """The format named by `--format`, else by the file's suffix."""
    fmt = (fmt or str(path).rsplit(".", 1)[-1]).lower()
    if fmt not in EXPORT_FORMATS:
        raise InputError(f"cannot export {path} as {fmt!r}: give --format ply or --format splat "
                         f"(or an output ending in .ply / .splat)")
    return fmt


def export_site(site, path, fmt: str | None = None, round: int | None = None,
                highlight_changes: bool = False) -> str:
    """Write the site's splat (now, or after `round`) as PLY or .splat; the changed Gaussians
    of that round (default: the latest) in magenta with `highlight_changes`. A one-line summary."""
    from pathlib import Path

    from oscd_core.splat_format import save_splat

    path, fmt = Path(path), export_format(path, fmt)
    if highlight_changes and round is None:
        round = latest_round(site)
    g = site.reference_splat(round=round)
    note = ""
    if highlight_changes:
        changed = changed_ids(site, round)
        g = highlighted_gaussians(g, changed)
        note = f", {len(changed)} changed since round {max(round - 1, 0)} in magenta"
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "ply":
        g.save_ply(path)
    else:
        save_splat(g, path)
    return (f"{path}: {len(g)} Gaussians of site {site.id}" + (f" after round {round}" if round is not None else "")
            + note)
