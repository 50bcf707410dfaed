"""Static HTML report of a site's inspection rounds (issue 6; METHOD.md §6 for the metrics).

One page per round: for every frame the inference image, the reference rendered at the
frame's estimated pose, the combined cue C, the online and refined masks over the image
and the ground truth when known; the round's summary, metrics and timings; the history
of the site so far as a small inline SVG plot (no plotting library needed). Images are
PNG files next to the page, so the report is a folder that opens in any browser.
"""

from __future__ import annotations

import html
import json
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

log = logging.getLogger(__name__)

_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse;margin:.5em 0}
td,th{padding:3px 8px;border-bottom:1px solid #ddd;text-align:right;font-size:13px}
th{background:#f4f4f4}
.frames td{text-align:center;vertical-align:top}
.frames img{width:200px;image-rendering:pixelated;display:block}
.cap{font-size:11px;color:#555}
.kv td:first-child{text-align:left;color:#555}
nav a{margin-right:1em}
"""
_ONLOAD = """<script>
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  document.body.setAttribute('data-images-loaded', ok + '/' + imgs.length);
});
</script>"""


# ---------------------------------------------------------------------------------------
# images
# ---------------------------------------------------------------------------------------
def _write_png(path: Path, rgb: np.ndarray) -> str:
    import cv2

    a = np.asarray(rgb)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), a):
        from oscd_core.errors import InputError

        raise InputError(f"cannot write {path}: check the report folder is writable")
    return path.name


def colormap(x: np.ndarray) -> np.ndarray:
    """A perceptual dark-blue → yellow ramp of x in [0, 1] (H×W → H×W×3 float)."""
    stops = np.array([[0.07, 0.04, 0.25], [0.23, 0.32, 0.55], [0.13, 0.57, 0.55], [0.37, 0.79, 0.38],
                      [0.99, 0.91, 0.14]])
    x = np.clip(np.nan_to_num(np.asarray(x, np.float32)), 0, 1) * (len(stops) - 1)
    i = np.minimum(x.astype(int), len(stops) - 2)
    f = (x - i)[..., None]
    return stops[i] * (1 - f) + stops[i + 1] * f


def overlay(image: np.ndarray, mask: np.ndarray, color=(1.0, 0.1, 0.1), alpha: float = 0.55) -> np.ndarray:
    out = np.asarray(image, np.float32).copy()
    m = np.asarray(mask, bool)
    out[m] = out[m] * (1 - alpha) + np.asarray(color, np.float32) * alpha
    return out


# ---------------------------------------------------------------------------------------
# the history plot
# ---------------------------------------------------------------------------------------
def svg_history(rows: Sequence[dict], width: int = 420, height: int = 180) -> str:
    """A line plot of F1, mIoU and the localised fraction per round, as inline SVG."""
    series = {"F1": ("f1", "#d62728"), "mIoU": ("miou", "#1f77b4"), "localised": ("loc", "#2ca02c")}
    rounds = [r["round"] for r in rows]
    pad_l, pad_b, pad_t, pad_r = 34, 24, 10, 90
    pw, ph = width - pad_l - pad_r, height - pad_t - pad_b
    lo, hi = (min(rounds), max(rounds)) if rounds else (1, 1)
    span = max(hi - lo, 1)

    def x(k):
        return pad_l + (pw * (k - lo) / span if hi > lo else pw / 2)

    def y(v):
        return pad_t + ph * (1 - float(v))

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
             f'aria-label="history of the site">',
             f'<rect x="{pad_l}" y="{pad_t}" width="{pw}" height="{ph}" fill="#fafafa" stroke="#ccc"/>']
    for v in (0, 0.5, 1):
        parts.append(f'<line x1="{pad_l}" x2="{pad_l + pw}" y1="{y(v):.1f}" y2="{y(v):.1f}" stroke="#e3e3e3"/>'
                     f'<text x="{pad_l - 4}" y="{y(v) + 4:.1f}" font-size="10" text-anchor="end">{v:g}</text>')
    for k in rounds:
        parts.append(f'<text x="{x(k):.1f}" y="{height - 8}" font-size="10" text-anchor="middle">{k}</text>')
    parts.append(f'<text x="{pad_l + pw / 2:.1f}" y="{height}" font-size="10" text-anchor="middle">round</text>')
    for i, (label, (key, color)) in enumerate(series.items()):
        pts = [(x(r["round"]), y(r[key])) for r in rows if r.get(key) is not None]
        if len(pts) > 1:
            parts.append('<polyline fill="none" stroke="{}" stroke-width="2" points="{}"/>'.format(
                color, " ".join(f"{a:.1f},{b:.1f}" for a, b in pts)))
        for a, b in pts:
            parts.append(f'<circle cx="{a:.1f}" cy="{b:.1f}" r="3" fill="{color}"/>')
        ly = pad_t + 14 + 16 * i
        parts.append(f'<line x1="{pad_l + pw + 8}" x2="{pad_l + pw + 24}" y1="{ly - 4}" y2="{ly - 4}" '
                     f'stroke="{color}" stroke-width="2"/><text x="{pad_l + pw + 28}" y="{ly}" '
                     f'font-size="11">{label}</text>')
    parts.append("</svg>")
    return "".join(parts)


def history_rows(site, upto: int | None = None) -> list[dict]:
    """One row per round of a site (up to round `upto`): status, frames, localised (count and
    fraction), F1, mIoU, tag, completion time; `oscd history`, the report and the demo use it."""
    rows = []
    for info in site.rounds():
        if upto is not None and info.round > upto:
            continue
        summary = site.round_summary(info.round) if info.frames else None
        m = summary.metrics if summary else {}
        upd = m.get("update") or {}
        sp = summary.splat if summary else None
        rows.append({"round": info.round, "status": info.status, "frames": info.frames,
                     "localised": info.localised, "loc": info.localised / info.frames if info.frames else None,
                     "f1": m.get("f1"), "miou": m.get("miou"), "tag": info.tag, "completed": info.completed,
                     "removed": upd.get("removed"), "added": upd.get("added"), "adapted": upd.get("adapted"),
                     "psnr_heldout": upd.get("psnr_heldout"),
                     "regions": [r.model_dump(mode="json") for r in sp.regions] if sp is not None and upd else []})
    return rows


# ---------------------------------------------------------------------------------------
# pages
# ---------------------------------------------------------------------------------------
def _kv_table(d: dict) -> str:
    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(_short(v))}</td></tr>" for k, v in d.items())
    return f'<table class="kv">{rows}</table>'


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_short(x)}" for k, x in v.items())
    return str(v)


def _find_image(folder: str | None, name: str) -> Path | None:
    if not folder:
        return None
    from oscd_core.io import IMAGE_SUFFIXES

    for suf in IMAGE_SUFFIXES:
        p = Path(folder) / f"{name}{suf}"
        if p.is_file():
            return p
    p = Path(folder) / name
    return p if p.is_file() else None


def _render_reference(gaussians, frames: dict, i: int) -> np.ndarray | None:
    from oscd_core.camera import Camera
    from oscd_core.render import rasterize

    if not bool(frames["localised"][i]):
        return None
    pose, K = frames["poses"][i], frames["intrinsics"][i]
    w, h = (int(v) for v in frames["sizes"][i])
    cam = Camera.from_K(K, w, h, pose[:3, :3], pose[:3, 3])
    import torch

    with torch.no_grad():
        return rasterize(gaussians, cam).color.clamp(0, 1).cpu().numpy()


def _update_section(site, k: int, frames: dict, names: list[str], inputs: dict, assets: Path) -> str:
    """The scene update of round k: counts, and its held-out frame (used by no update step)
    rendered from the updated scene beside the real frame."""
    from oscd_core.io import read_image

    upd = (site.round_summary(k).metrics or {}).get("update")
    if not upd:
        return "<h2>Scene update</h2><p>not run this round (--no-update)</p>"
    text = (f"<h2>Scene update</h2><p>{upd.get('removed')} Gaussians removed, {upd.get('added')} added, "
            f"{upd.get('adapted')} appearance-adapted, {upd.get('reshaped')} reshaped; {upd.get('gaussians')} "
            f"Gaussians; {_short(upd.get('seconds'))} s.</p>")
    name = upd.get("heldout")
    if not name or name not in names:
        return text
    i = names.index(name)
    path = _find_image(inputs.get("frames_dir"), name)
    try:
        updated = site.reference_splat(round=k)
        render = _render_reference(updated, frames, i)
    except Exception as exc:  # noqa: BLE001 - a report without the render is still a report
        log.warning("report: no render of the updated scene of round %d (%s)", k, exc)
        render = None
    cells = []
    if path is not None:
        cells.append(("real frame", _write_png(assets / f"{name}_heldout_real.png", read_image(path))))
    if render is not None:
        cells.append(("updated scene", _write_png(assets / f"{name}_heldout_updated.png", render)))
    tds = "".join(f'<td><img src="{assets.name}/{src}" alt="{label}"><div class="cap">{label}</div></td>'
                  for label, src in cells)
    psnr = upd.get("psnr_heldout")
    before = upd.get("psnr_heldout_before")
    cap = (f"held-out frame {html.escape(name)}" + (f" · PSNR {psnr:.2f} dB" if psnr is not None else "")
           + (f" (round {k - 1}'s scene: {before:.2f} dB)" if before is not None else ""))
    return text + f'<table class="frames"><tr><td colspan="{len(cells)}">{cap}</td></tr><tr>{tds}</tr></table>'


def write_round_page(site, k: int, out: Path, nav: str = "") -> Path:
    """Write `out/round_NNN.html` and its images into `out/round_NNN/`."""
    from oscd_core.io import read_image, read_mask

    summary = site.round_summary(k)
    view = site.view()
    frames = view.frames(k)
    names = [str(n) for n in frames["names"]]
    metrics = dict(summary.metrics)
    inputs = metrics.pop("inputs", {}) or {}
    per_frame = metrics.pop("per_frame", {}) or {}
    h, w = summary.image_size
    assets = out / f"round_{k:03d}"
    try:
        reference = site.reference_splat(round=k - 1)
    except Exception as exc:  # noqa: BLE001 - a report without renders is still a report
        log.warning("report: no reference splat before round %d (%s)", k, exc)
        reference = None
    has_cues = True
    rows = []
    for i, name in enumerate(names):
        cells = []
        img_path = _find_image(inputs.get("frames_dir"), name)
        image = read_image(img_path) if img_path else np.zeros((h, w, 3), np.float32)
        if image.shape[:2] != (h, w):
            image = np.zeros((h, w, 3), np.float32)
        cells.append(("image", _write_png(assets / f"{name}_image.png", image) if img_path else None))
        ren = _render_reference(reference, frames, i) if reference is not None else None
        cells.append(("reference render", _write_png(assets / f"{name}_render.png", ren) if ren is not None else None))
        cue = None
        if has_cues:
            try:
                cue = np.asarray(view.cues(k, i), np.float32)
            except Exception:  # noqa: BLE001 - the round stored no cues
                has_cues = False
        if cue is not None:
            c = cue[0] if cue.ndim == 3 else cue
            cells.append(("cue C", _write_png(assets / f"{name}_cue.png", colormap(c / max(float(c.max()), 1e-6)))))
        else:
            cells.append(("cue C", None))
        online = view.masks(k, i, "online")
        cells.append(("online mask", _write_png(assets / f"{name}_online.png", overlay(image, online))))
        try:
            refined = view.masks(k, i, "refined")
            cells.append(("refined mask", _write_png(assets / f"{name}_refined.png", overlay(image, refined))))
        except Exception:  # noqa: BLE001 - the round was not refined (yet)
            cells.append(("refined mask", None))
        gt_path = _find_image(inputs.get("gt_dir"), name)
        if gt_path is not None:
            gt = read_mask(gt_path, (h, w))
            cells.append(("ground truth", _write_png(assets / f"{name}_gt.png", overlay(image, gt, (0.1, 0.9, 0.2)))))
        else:
            cells.append(("ground truth", None))
        score = per_frame.get(name, {}).get("refined")
        cap = (f"{html.escape(name)} · {'localised' if frames['localised'][i] else 'not localised'}"
               + (f" · F1 {score['f1']:.3f} IoU {score['iou']:.3f}" if score else ""))
        tds = "".join(f'<td><img src="{assets.name}/{src}" alt="{label} of {html.escape(name)}">'
                      f'<div class="cap">{label}</div></td>' if src else
                      f'<td class="cap">{label}: n/a</td>' for label, src in cells)
        rows.append(f'<tr><td colspan="{len(cells)}" style="text-align:left">{cap}</td></tr><tr>{tds}</tr>')
    hist = history_rows(site, upto=k)
    hist_table = "".join(f"<tr><td>{r['round']}</td><td>{r['status']}</td><td>{r['frames']}</td>"
                         f"<td>{r['localised']}</td><td>{_short(r['f1']) if r['f1'] is not None else '-'}</td>"
                         f"<td>{_short(r['miou']) if r['miou'] is not None else '-'}</td></tr>" for r in hist)
    info = {"status": summary.status, "stages": ", ".join(summary.stages), "frames": summary.frames,
            "localised": summary.localised, "tag": summary.tag or "-", **metrics}
    splat = ""
    if summary.splat is not None:
        sp = summary.splat
        splat = (f"<p>Scene: {sp.gaussians_before} → {sp.gaussians_after} Gaussians (+{sp.added} −{sp.removed} "
                 f"~{sp.modified}), {len(sp.regions)} changed region(s).</p>")
    splat += _update_section(site, k, frames, names, inputs, assets)
    page = f"""<!DOCTYPE html><html><head><meta charset="utf-8">
<title>oscd · site {html.escape(site.id)} · round {k}</title><style>{_CSS}</style></head><body>
<nav>{nav}</nav>
<h1>Site {html.escape(site.id)} — inspection round {k}</h1>
<h2>Summary</h2>{_kv_table(info)}{splat}
<h2>Timings</h2>{_kv_table(summary.timings) if summary.timings else '<p>none recorded</p>'}
<h2>History</h2>{svg_history(hist)}
<table><tr><th>round</th><th>status</th><th>frames</th><th>localised</th><th>F1</th><th>mIoU</th></tr>{hist_table}</table>
<h2>Frames</h2><table class="frames">{''.join(rows)}</table>
{_ONLOAD}</body></html>"""
    path = out / f"round_{k:03d}.html"
    path.write_text(page)
    return path


def write_report(site, out: str | Path, rounds: Sequence[int] | None = None) -> list[Path]:
    """Write the report pages of `rounds` (default: every round) and an index; returns the paths."""
    from oscd_core.errors import StoreError

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    known = [r.round for r in site.rounds()]
    if not known:
        raise StoreError(f"site {site.id!r} has no inspection rounds yet; run one first (oscd round run)")
    todo = list(known if rounds is None else rounds)
    for k in todo:
        if k not in known:
            raise StoreError(f"site {site.id!r} has no round {k}; rounds: {known}")
    nav = '<a href="index.html">index</a>' + "".join(f'<a href="round_{k:03d}.html">round {k}</a>' for k in known)
    pages = [write_round_page(site, k, out, nav) for k in todo]
    hist = history_rows(site)
    links = "".join(f'<li><a href="round_{r["round"]:03d}.html">round {r["round"]}</a> — {r["status"]}, '
                    f'{r["frames"]} frames, F1 {_short(r["f1"]) if r["f1"] is not None else "-"}</li>' for r in hist)
    info = site.info()
    index = out / "index.html"
    index.write_text(f"""<!DOCTYPE html><html><head><meta charset="utf-8"><title>oscd · site {html.escape(site.id)}</title>
<style>{_CSS}</style></head><body><h1>Site {html.escape(site.id)} ({html.escape(info.name)})</h1>
<p>{info.n_gaussians or 0} Gaussians in the current scene; completed rounds {info.completed_rounds}.</p>
{svg_history(hist)}<ul>{links}</ul>
<script type="application/json" id="history">{html.escape(json.dumps(hist, default=str))}</script>
{_ONLOAD}</body></html>""")
    return [index, *pages]
