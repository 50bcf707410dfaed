"""Changes injected consistently in 3D into a real capture: the real-image change benchmark
(issue 12; the PASLCD setting of METHOD.md §0 on real photos).

`inject_site(real_dir, seed, out)` splits a real capture (images + COLMAP model) into
reference and inference views, estimates the real scene's depth at every view
(`inject_capture.scene_depths`), and injects relevant changes: objects *added* (the
generator's textured solids on real surfaces, composited into the inference images with
occlusion by the real scene, brightness matched to their surroundings, a contact shadow),
objects *removed* (the same, composited into the reference images only) and *repainted*
surface patches (a 3D rectangle on a near-planar real surface, recoloured or retextured in
every inference view that sees it). It writes a site in the PASLCD layout with exact GT
masks and a manifest; same inputs + seed → identical files. See design.md.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..camera import Camera, fit_plane, write_colmap_text
from ..errors import InputError
from ..io import to_uint8
from .generate import MANIFEST, write_site_atomically
from .inject_capture import Capture, load_capture, scene_depths
from .inject_geometry import (ObjectView, SurfaceFrame, backproject_map, frame_from_normal,
                              local_support, object_state, patch_mask, penetration, render_object, visible_pixels)
from .raycast import DeviceTextures
from .scene import INDOOR_CATEGORIES, OUTDOOR_CATEGORIES, make_object
from .textures import OBJECT_KINDS, TextureBank, TextureBankBuilder

log = logging.getLogger(__name__)

INJECTOR = "oscd_core.synthetic.inject"
INJECTOR_VERSION = "1.0"
KINDS = ("added", "removed", "repainted")
CATEGORIES = tuple(dict.fromkeys(INDOOR_CATEGORIES + OUTDOOR_CATEGORIES))
WALL_CATEGORIES = ("crate", "cabinet", "stack", "ball", "boulder")   # solids that may stick out of a wall
FLOOR_TILT_DEG, WALL_TILT_DEG = 35.0, 65.0
GAMMA = 2.2


class InjectConfig(BaseModel):
    """Settings of `inject_site`; every field is its effective value."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_side: int = Field(480, description="working size: longer image side in pixels (never upscaled)")
    n_reference: int | None = Field(None, description="reference views (default round(2N/3)); the rest are inference")
    n_changes: int = Field(3, description="relevant changes, cycling added, removed, repainted; 0 = no-change site")
    jitter: float = Field(0.0, description="global photometric jitter of the inference images: exposure ±j, "
                                           "white balance ±j/2, gamma ±j/2")
    depth_iterations: int = Field(300, description="iterations of the quick depth 3DGS")
    depth_train_side: int = Field(160, description="longer image side the depth 3DGS trains at")
    min_views: int = Field(3, description="inference views that must see a change")
    min_pixels: int = Field(150, description="pixels (at the working size) a view must see of a change")
    min_reference_views: int = Field(2, description="reference views that must see a removed object")
    object_size: tuple[float, float] = Field((0.08, 0.14), description="object size / scene depth at its spot")
    patch_size: tuple[float, float] = Field((0.05, 0.09), description="patch half-side / scene depth at its spot")
    min_patch_fill: float = Field(0.6, description="share of a patch's projected rectangle its real surface must fill")
    max_plane_rms: float = Field(0.12, description="plane-fit rms / support radius a surface must stay under")
    occlusion_tol: float = Field(0.03, description="relative depth margin of the occlusion test")
    visibility_scale: float = Field(0.5, description="resolution factor of the placement visibility renders")
    shadow_strength: float = Field(0.45, description="darkening of the real surface in an object's full shadow")
    brightness: tuple[float, float] = Field((0.6, 1.4), description="object brightness / its surroundings' median")
    max_tries: int = Field(80, description="candidate spots per change before giving up on it")


@dataclass
class Injected:
    """One change: its manifest entry and what it does to each view."""

    doc: dict
    objects: dict[str, ObjectView] = field(default_factory=dict)      # view → rendered object (added/removed)
    patches: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)   # view → (mask, local xy)
    texture: np.ndarray | None = None        # a retextured patch's albedo texture


# ---------------------------------------------------------------------------------------
# the entry point
# ---------------------------------------------------------------------------------------
def inject_site(real_dir: str | Path, seed: int, out: str | Path, config: InjectConfig | None = None,
                preview: bool = False, cache: str | Path | None = None, colmap: str | Path | None = None,
                sfm: bool = False) -> Path:
    """Write a site with changes injected into the real capture `real_dir` into `out`.

    `out` must be missing, empty or an earlier output (it is replaced). `cache` holds the
    undistorted images and the depth of the capture (default $OSCD_CACHE/inject)."""
    cfg = config or InjectConfig()
    out = Path(out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MANIFEST).is_file())):
        raise InputError(f"{out} exists and is not an earlier site; choose an empty or new folder")
    cap = load_capture(real_dir, cfg.max_side, cfg.n_reference, colmap, cache, sfm)
    depths, depth_info = scene_depths(cap, cache, cfg.depth_iterations, cfg.depth_train_side)
    write_site_atomically(out, lambda tmp: _inject(cap, depths, depth_info, seed, cfg, tmp), preview)
    return out


def _inject(cap: Capture, depths: dict[str, np.ndarray], depth_info: dict, seed: int, cfg: InjectConfig,
            out: Path) -> dict:
    rng = np.random.default_rng([seed, 12])
    tex_bank = _texture_bank(np.random.default_rng([seed, 12, 1]))
    tex = DeviceTextures(tex_bank)
    flat = len(tex_bank.images) - 1
    up = _world_up(cap)
    kinds = [KINDS[i % len(KINDS)] for i in range(cfg.n_changes)]
    changes: list[Injected] = []
    for i, kind in enumerate(kinds):
        ch = None
        for _ in range(cfg.max_tries):
            ch = (_try_patch(cap, depths, cfg, rng, tex_bank, changes, i + 1) if kind == "repainted" else
                  _try_object(cap, depths, cfg, rng, tex, tex_bank, flat, up, changes, kind, i + 1))
            if ch is not None:
                break
        if ch is None:
            log.warning("no spot found for change %d (%s) after %d tries: skipped", i + 1, kind, cfg.max_tries)
            continue
        changes.append(ch)
        log.info("change %d: %s, seen by %d inference views", i + 1, kind, ch.doc["n_views"])

    ref_dir, inf_dir, gt_dir = out / "reference_scene", out / "inference_scene", out / "gt_mask"
    for d in (ref_dir / "images", inf_dir / "images", gt_dir):
        d.mkdir(parents=True, exist_ok=True)
    for n in cap.reference:
        img = _composite(cap.images[n], n, [c for c in changes if c.doc["kind"] == "removed"], cap, depths, cfg)
        _png(ref_dir / "images" / f"{n}.png", to_uint8(img))
    jit_rng = np.random.default_rng([seed, 12, 2])
    for n in cap.inference:
        img = _composite(cap.images[n], n, [c for c in changes if c.doc["kind"] != "removed"], cap, depths, cfg)
        img = _jitter(img, cfg.jitter, jit_rng)
        _png(inf_dir / "images" / f"{n}.png", to_uint8(img))
        mask = np.zeros(depths[n].shape, bool)
        for c in changes:
            if n in c.objects:
                mask |= c.objects[n].mask
            if n in c.patches:
                mask |= c.patches[n][0]
        _png(gt_dir / f"{n}.png", mask.astype(np.uint8) * 255)
    for d, names in ((ref_dir, cap.reference), (inf_dir, cap.inference)):
        write_colmap_text(d / "sparse_gt", {f"{n}.png": cap.cameras[n] for n in names}, cap.points, cap.colors)
    cam0 = cap.cameras[cap.names[0]]
    docs = [c.doc for c in changes]
    manifest = {
        "generator": INJECTOR, "generator_version": INJECTOR_VERSION, "seed": seed,
        "source": str(cap.root), "source_key": cap.key, "undistorted": cap.undistorted,
        "config": cfg.model_dump(mode="json"), "image_size": [cam0.width, cam0.height],
        "split_rule": "views sorted by name; inference view j is the one at position floor((j + 1/2) N / n_inf), "
                      "the others are the reference",
        "world_up": [round(float(v), 6) for v in up],
        "depth": {k: v for k, v in depth_info.items() if k != "per_view"} | {"per_view": depth_info.get("per_view")},
        "reference": {"dir": "reference_scene", "views": [f"{n}.png" for n in cap.reference],
                      "sources": {f"{n}.png": cap.source_names[n] for n in cap.reference}},
        "layout": {"reference": "reference_scene/{images/*.png, sparse_gt/ (COLMAP text, PINHOLE, working size)}",
                   "inference": "inference_scene/{images/*.png, sparse_gt/}", "gt_mask": "gt_mask/*.png, 0/255, "
                   "255 = visible pixels of an added object, where a removed object would be visible, a repainted "
                   "patch"},
        "rounds": [{"round": 1, "dir": ".", "inference_dir": "inference_scene", "gt_mask_dir": "gt_mask",
                    "views": [f"{n}.png" for n in cap.inference],
                    "sources": {f"{n}.png": cap.source_names[n] for n in cap.inference},
                    "changes": docs, "distractors": _distractor_docs(cfg)}],
        "changes": docs, "n_rounds": 1,
    }
    with open(out / MANIFEST, "w") as f:
        json.dump(manifest, f, indent=1)
        f.write("\n")
    return manifest


# ---------------------------------------------------------------------------------------
# placing changes
# ---------------------------------------------------------------------------------------
def _texture_bank(rng: np.random.Generator) -> TextureBank:
    tb = TextureBankBuilder(rng)
    for k in rng.permutation(OBJECT_KINDS)[:12]:
        tb.add(str(k), 256)
    bank = tb.build()
    return TextureBank(bank.names + ("flat",), bank.images + (np.full((16, 16, 3), 0.5, np.float32),))


def _world_up(cap: Capture) -> np.ndarray:
    """The mean image-up direction of the cameras (COLMAP's +y points down in an image)."""
    v = np.mean([-cap.cameras[n].R[1] for n in cap.names], 0)
    return v / max(np.linalg.norm(v), 1e-9)


def _surface_spot(cap: Capture, depths, cfg: InjectConfig, rng, size_range, need_support: float):
    """A random pixel of a random inference view on a near-planar real surface that faces it:
    (view, world point, normal, depth, size) or None. `size` is drawn from size_range × depth;
    the plane is fitted within need_support × size."""
    view = cap.inference[int(rng.integers(len(cap.inference)))]
    cam, depth = cap.cameras[view], depths[view]
    H, W = depth.shape
    row, col = int(rng.integers(int(0.1 * H), int(0.9 * H))), int(rng.integers(int(0.1 * W), int(0.9 * W)))
    z = float(depth[row, col])
    if z <= 0:
        return None
    size = z * float(rng.uniform(*size_range))
    world = backproject_map(cam, depth)
    sup = local_support(cam, world, depth, row, col, need_support * size)
    if len(sup) < 30:
        return None
    c, n, rms = fit_plane(sup)
    if rms > cfg.max_plane_rms * need_support * size:
        return None
    p = world.reshape(H, W, 3)[row, col]
    to_cam = cam.center - p
    if n @ to_cam < 0:
        n = -n
    if n @ to_cam / np.linalg.norm(to_cam) < 0.25:       # seen too obliquely
        return None
    p = p - n * float((p - c) @ n)                        # onto the fitted plane
    return view, p, n, z, size, sup


def _far_from(changes: list[Injected], p: np.ndarray, r: float) -> bool:
    for c in changes:
        q, rq = np.asarray(c.doc["where"]["point"]), c.doc["where"]["radius"]
        if np.linalg.norm(q - p) < 1.3 * (r + rq):
            return False
    return True


def _light_for(cap: Capture, frame: SurfaceFrame, up: np.ndarray, rng) -> np.ndarray:
    """A sun direction in the local frame: from above the cameras' side, never behind the surface."""
    p = frame.origin
    towards = np.mean([cap.cameras[n].center for n in cap.names], 0) - p
    h = towards - up * (towards @ up)
    h = h / max(np.linalg.norm(h), 1e-9)
    side = np.cross(up, h)
    az, el = math.radians(rng.uniform(-70, 70)), math.radians(rng.uniform(40, 65))
    L = math.sin(el) * up + math.cos(el) * (math.cos(az) * h + math.sin(az) * side)
    Ll = frame.R.T @ L
    if Ll[2] < 0.35:
        Ll = Ll + (0.35 - Ll[2]) * np.array([0.0, 0.0, 1.0]) * 1.5
    return Ll / np.linalg.norm(Ll)


def _try_object(cap: Capture, depths, cfg: InjectConfig, rng, tex: DeviceTextures, bank: TextureBank, flat: int,
                up: np.ndarray, changes: list[Injected], kind: str, index: int) -> Injected | None:
    cat = str(rng.choice(CATEGORIES))
    obj = make_object(cat, index, (0.0, 0.0), float(rng.uniform(0, 2 * math.pi)), rng,
                      tuple(range(len(bank.images) - 1)))
    lo, hi = (np.asarray(v) for v in obj.aabb())
    extent = float(np.max(hi - lo))
    spot = _surface_spot(cap, depths, cfg, rng, cfg.object_size, need_support=0.5 * obj.footprint / extent + 0.15)
    if spot is None:
        return None
    view, p, n, z, size, sup = spot
    tilt = math.degrees(math.acos(float(np.clip(n @ up, -1, 1))))
    if not (tilt <= FLOOR_TILT_DEG or (WALL_TILT_DEG <= tilt <= 180 - WALL_TILT_DEG and cat in WALL_CATEGORIES)):
        return None                                       # slopes, and tables or benches on walls
    scale = size / extent
    radius = obj.footprint * scale
    if not _far_from(changes, p, radius):
        return None
    frame = frame_from_normal(p, n, up, scale)
    if penetration(frame, obj, sup) > 0.05:
        return None
    light = _light_for(cap, frame, up, rng)
    state = object_state(obj, light, 2.5 * obj.footprint, flat)
    inf_px = {v: visible_pixels(frame, state, obj.id, cap.cameras[v], depths[v], cfg.occlusion_tol,
                                cfg.visibility_scale) for v in cap.inference}
    if sum(px >= cfg.min_pixels for px in inf_px.values()) < cfg.min_views:
        return None
    if kind == "removed":
        ref_px = {v: visible_pixels(frame, state, obj.id, cap.cameras[v], depths[v], cfg.occlusion_tol,
                                    cfg.visibility_scale) for v in cap.reference}
        if sum(px >= cfg.min_pixels for px in ref_px.values()) < cfg.min_reference_views:
            return None
    # the exact renders: inference views (GT; composited for `added`), reference views for `removed`
    ch = Injected({})
    ratio = float(rng.uniform(*cfg.brightness))
    for v in cap.inference + (cap.reference if kind == "removed" else []):
        ov = render_object(frame, state, obj.id, cap.cameras[v], depths[v], tex, cfg.occlusion_tol)
        if ov.alpha.any() or ov.shadow.any():
            ch.objects[v] = ov
    visible = {f"{v}.png": ch.objects[v].pixels for v in cap.inference if v in ch.objects and ch.objects[v].pixels}
    n_views = sum(px >= cfg.min_pixels for px in visible.values())
    if n_views < cfg.min_views:
        return None
    ch.doc = {"id": index, "kind": kind, "object_name": f"{cat}_{index}", "category": cat,
              "object": obj.to_dict(), "frame": frame.to_dict(),
              "where": {"point": [round(float(v), 6) for v in p], "normal": [round(float(v), 6) for v in n],
                        "radius": round(float(radius), 6), "placed_from": f"{view}.png",
                        "surface_tilt_deg": round(math.degrees(math.acos(float(np.clip(abs(n @ up), 0, 1)))), 2)},
              "light_local": [round(float(v), 6) for v in light], "brightness_ratio": round(ratio, 6),
              "composited_into": "reference" if kind == "removed" else "inference",
              "visible_in": visible, "n_views": n_views}
    if kind == "removed":
        ch.doc["reference_visible_in"] = {f"{v}.png": ch.objects[v].pixels for v in cap.reference
                                          if v in ch.objects and ch.objects[v].pixels}
    return ch


def _try_patch(cap: Capture, depths, cfg: InjectConfig, rng, bank: TextureBank, changes: list[Injected],
               index: int) -> Injected | None:
    spot = _surface_spot(cap, depths, cfg, rng, cfg.patch_size, need_support=1.3)
    if spot is None:
        return None
    view, p, n, z, a, _ = spot
    if not _far_from(changes, p, a * 1.42):
        return None
    up = _world_up(cap)
    frame = frame_from_normal(p, n, up, a)          # local unit = the patch half-side
    half = (1.0, float(rng.uniform(0.6, 1.0)))
    ch = Injected({})
    visible = {}
    solid = 0
    for v in cap.inference:
        m, xy = patch_mask(frame, half, cap.cameras[v], depths[v], thickness=0.12)
        if m.any():
            ch.patches[v] = (m, xy)
            visible[f"{v}.png"] = int(m.sum())
            # the real surface must fill most of the projected rectangle: a patch on relief or
            # on noisy depth would be a scatter of pixels, not a repainted surface
            solid += m.sum() >= max(cfg.min_pixels, cfg.min_patch_fill * _rect_area(frame, half, cap.cameras[v]))
    n_views = sum(px >= cfg.min_pixels for px in visible.values())
    if n_views < cfg.min_views or solid < cfg.min_views:
        return None
    mode = "retexture" if rng.random() < 0.5 else "recolour"
    params: dict = {"mode": mode}
    if mode == "recolour":
        g = rng.uniform(0.35, 1.6, 3)
        g = g / max(float(g.mean()), 0.5) ** 0.5
        if np.ptp(np.log(g)) < 0.5:                   # make sure the hue really changes
            g[int(rng.integers(3))] *= 1.8
        params["gains"] = [round(float(v), 6) for v in g]
    else:
        params["texture"] = int(rng.integers(len(bank.images) - 1))
        params["texture_name"] = bank.names[params["texture"]]
        params["tile"] = round(float(rng.uniform(0.8, 2.0)), 6)
        params["offset"] = [round(float(v), 6) for v in rng.random(2)]
        params["mix"] = round(float(rng.uniform(0.6, 0.9)), 6)
    ch.doc = {"id": index, "kind": "repainted", "params": params, "frame": frame.to_dict(),
              "patch_half_size": [round(a * h, 6) for h in half],
              "where": {"point": [round(float(v), 6) for v in p], "normal": [round(float(v), 6) for v in n],
                        "radius": round(float(a * 1.42), 6), "placed_from": f"{view}.png",
                        "surface_tilt_deg": round(math.degrees(math.acos(float(np.clip(abs(n @ up), 0, 1)))), 2)},
              "visible_in": visible, "n_views": n_views}
    if mode == "retexture":
        ch.texture = bank.images[params["texture"]]
    return ch


def _rect_area(frame: SurfaceFrame, half: tuple[float, float], cam: Camera) -> int:
    """Pixels of the image covered by the patch rectangle projected (without occlusion)."""
    corners = np.array([[sx * half[0], sy * half[1], 0.0] for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    uv, z = cam.project(frame.to_world(corners))
    if (z <= 0).any():
        return cam.width * cam.height
    poly = np.zeros((cam.height, cam.width), np.uint8)
    cv2.fillPoly(poly, [np.round(uv - 0.5).astype(np.int32)], 1)
    return int(poly.sum())


# ---------------------------------------------------------------------------------------
# compositing
# ---------------------------------------------------------------------------------------
def _luma(x: np.ndarray) -> np.ndarray:
    return x @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def _composite(img: np.ndarray, view: str, changes: list[Injected], cap: Capture, depths, cfg: InjectConfig
               ) -> np.ndarray:
    """The view with its changes: patches first, then contact shadows, then objects far to near
    (in linear light)."""
    lin = np.clip(img, 0, 1).astype(np.float32) ** GAMMA
    for c in changes:
        if view in c.patches:
            lin = _repaint(lin, *c.patches[view], c.doc["params"], c.texture)
    objs = [c for c in changes if view in c.objects]
    for c in objs:
        ov = c.objects[view]
        if ov.shadow.any():
            s = cv2.GaussianBlur(ov.shadow, (0, 0), 1.0) * (1.0 - ov.alpha)
            lin = lin * (1.0 - cfg.shadow_strength * s)[..., None]
    objs.sort(key=lambda c: -float(np.median(c.objects[view].depth[c.objects[view].depth > 0]))
              if (c.objects[view].depth > 0).any() else 0.0)
    for c in objs:
        ov = c.objects[view]
        if not ov.alpha.any():
            continue
        core = ov.alpha > 0
        ring = cv2.dilate(core.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        ring &= ~core
        around = float(np.median(_luma(lin[ring]))) if ring.any() else float(np.median(_luma(lin)))
        own = float(np.mean(_luma(ov.radiance[core]))) if core.any() else 1.0
        gain = c.doc["brightness_ratio"] * max(around, 0.02) / max(own, 1e-4)
        a = ov.alpha[..., None]
        lin = lin * (1.0 - a) + a * np.clip(ov.radiance * gain, 0, 1)
    return np.clip(lin, 0, 1) ** (1.0 / GAMMA)


def _repaint(lin: np.ndarray, mask: np.ndarray, xy: np.ndarray, params: dict, tex: np.ndarray | None) -> np.ndarray:
    """A patch recoloured (per-channel gains) or retextured (the texture at the patch's own
    3D coordinates, modulated by the real shading) in linear light."""
    out = lin.copy()
    px = lin[mask]
    if params["mode"] == "recolour":
        out[mask] = np.clip(px * np.asarray(params["gains"], np.float32), 0, 1)
        return out
    S = tex.shape[0]
    u = (xy[mask, 0] / params["tile"] + params["offset"][0]) * S
    v = (xy[mask, 1] / params["tile"] + params["offset"][1]) * S
    ui, vi = np.floor(u).astype(int) % S, np.floor(v).astype(int) % S
    t = (tex[vi, ui] ** GAMMA).astype(np.float32)
    shade = _luma(px) / max(float(np.mean(_luma(px))), 1e-4)     # keep the real shading
    new = t * (float(np.mean(_luma(px))) / max(float(np.mean(_luma(t))), 1e-4)) * shade[:, None]
    out[mask] = np.clip(params["mix"] * new + (1 - params["mix"]) * px, 0, 1)
    return out


def _jitter(img: np.ndarray, j: float, rng: np.random.Generator) -> np.ndarray:
    e, wb, g = rng.uniform(-1, 1), rng.uniform(-1, 1, 3), rng.uniform(-1, 1)   # drawn always: same stream
    if j <= 0:
        return img
    lin = np.clip(img, 0, 1) ** GAMMA * (1 + j * e) * (1 + 0.5 * j * wb).astype(np.float32)
    return np.clip(lin, 0, 1) ** ((1 + 0.5 * j * g) / GAMMA)


def _distractor_docs(cfg: InjectConfig) -> list[dict]:
    d = [{"kind": "real_capture", "note": "the photos' own exposure, blur and lighting differences"}]
    if cfg.jitter > 0:
        d.append({"kind": "photometric_jitter", "amplitude": cfg.jitter})
    return d




def _png(path: Path, arr: np.ndarray) -> None:
    a = arr if arr.ndim == 2 else cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), a, [cv2.IMWRITE_PNG_COMPRESSION, 6]):
        raise InputError(f"cannot write {path}: check the output folder is writable")
