"""Relevant changes and distractors of an inspection round (issue 3; METHOD.md §0).

A round turns the site state left by the previous round into a new one by 5–16
relevant changes — object added, removed, moved (translated and/or rotated), surface
changed (recoloured or retextured), some of them subtle — each kept only if enough
inference views see it. Distractors change the capture, never the objects: exposure,
white balance, gamma, a moved light (the shadows move) and sensor noise.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..camera import Camera
from .presets import SynthConfig
from .raycast import Illumination, id_maps_batched
from .scene import (INDOOR_CATEGORIES, OUTDOOR_CATEGORIES, Light, SceneObject, SiteState, _r,
                    place_new_object)

log = logging.getLogger(__name__)

KINDS = ("added", "removed", "moved", "surface")


@dataclass(frozen=True)
class Change:
    """One relevant change; `before` / `after` are the object in the two states (None when absent)."""

    round: int
    kind: str
    object_id: int
    subtle: bool
    params: dict = field(default_factory=dict)
    before: SceneObject | None = None
    after: SceneObject | None = None

    def to_dict(self) -> dict:
        obj = self.after or self.before
        d = {"round": self.round, "kind": self.kind, "object_id": self.object_id, "object_name": obj.name,
             "category": obj.category, "subtle": self.subtle, "params": self.params}
        for key, o in (("box_before", self.before), ("box_after", self.after)):
            if o is None:
                d[key] = None
            else:
                lo, hi = o.aabb()
                d[key] = {"min": lo, "max": hi}
        return d


# ---------------------------------------------------------------------------------------
# single changes
# ---------------------------------------------------------------------------------------
def _add(state: SiteState, rng, subtle: bool, cats) -> tuple[SceneObject | None, SceneObject | None, dict]:
    small = [c for c in cats if c in ("ball", "bollard")]
    cat = str(rng.choice(small if subtle else cats))
    obj = place_new_object(state, cat, rng, tries=10)
    return None, obj, {}


def _remove(state, obj: SceneObject, rng, subtle):
    return obj, None, {}


def _move(state: SiteState, obj: SceneObject, rng, subtle):
    dist = rng.uniform(0.12, 0.25) if subtle else rng.uniform(0.3, 0.9)
    a = rng.uniform(0, 2 * math.pi)
    rotate = rng.random() < 0.5
    dyaw = 0.0
    if rotate:
        dyaw = math.radians(rng.uniform(10, 20) if subtle else rng.uniform(20, 70)) * (1 if rng.random() < 0.5 else -1)
    translate = (not rotate) or rng.random() < 0.6
    dx, dy = (dist * math.cos(a), dist * math.sin(a)) if translate else (0.0, 0.0)
    moved = replace(obj, position=(obj.position[0] + dx, obj.position[1] + dy, obj.position[2]), yaw=obj.yaw + dyaw)
    if not state.fits(moved, ignore=obj.id):
        return obj, None, None
    return obj, moved, {"translation": [_r(dx), _r(dy), 0.0], "yaw_delta_deg": _r(math.degrees(dyaw))}


def _surface(state: SiteState, obj: SceneObject, rng, subtle):
    parts = []
    if subtle:
        mode = "recolour"
        f = np.ones(3)
        ch = rng.permutation(3)[: int(rng.integers(1, 3))]
        f[ch] = 1.0 + rng.uniform(0.15, 0.25, len(ch)) * rng.choice([-1, 1], len(ch))
    else:
        mode = "retexture" if rng.random() < 0.5 else "recolour"
        f = rng.uniform(0.35, 1.6, 3)
        f /= max(float(f.mean()), 0.5) ** 0.5
    before_mats, after_mats = [], []
    for p in obj.parts:
        m = p.material
        if mode == "retexture":
            choices = [t for t in state.object_textures if t != m.tex]
            m2 = replace(m, tex=int(rng.choice(choices)), offset=(float(rng.random()), float(rng.random())))
        else:
            m2 = replace(m, tint=tuple(float(np.clip(t * fi, 0.2, 1.6)) for t, fi in zip(m.tint, f)))
        before_mats.append(m.to_dict())
        after_mats.append(m2.to_dict())
        parts.append(replace(p, material=m2))
    return obj, replace(obj, parts=tuple(parts)), {"mode": mode, "materials_before": before_mats,
                                                   "materials_after": after_mats}


def apply_change(state: SiteState, kind: str, rng: np.random.Generator, subtle: bool, cats,
                 exclude: set[int]) -> tuple[SiteState, SceneObject | None, SceneObject | None, dict] | None:
    """Draw one change of `kind`; returns (new state, before, after, params) or None."""
    if kind == "added":
        before, after, params = _add(state, rng, subtle, cats)
        if after is None:
            return None
    else:
        pool = [o for o in state.movable if o.id not in exclude]
        if subtle and kind == "removed":
            pool = [o for o in pool if o.small] or pool
        if not pool:
            return None
        obj = pool[int(rng.integers(len(pool)))]
        fn = {"removed": _remove, "moved": _move, "surface": _surface}[kind]
        before, after, params = fn(state, obj, rng, subtle)
        if params is None:
            return None
    objs = [o for o in state.objects if before is None or o.id != before.id]
    if after is not None:
        objs.append(after)
    return state.with_objects(objs), before, after, params


def sample_round_changes(config: SynthConfig, state: SiteState, cams: list[Camera], rng: np.random.Generator,
                         round_index: int, device: str = "cpu") -> tuple[SiteState, list[Change]]:
    """Apply a round's relevant changes to `state`, each seen by enough of `cams`."""
    cc = config.changes
    n = int(rng.integers(cc.n_changes[0], cc.n_changes[1] + 1))
    kinds = [KINDS[i % len(KINDS)] for i in range(n)]
    rng.shuffle(kinds)
    n_subtle = int(round(n * cc.subtle_fraction))
    subtle_flags = [i < n_subtle for i in range(n)]
    rng.shuffle(subtle_flags)
    cats = INDOOR_CATEGORIES if config.site == "indoor" else OUTDOOR_CATEGORIES
    small = [c.scaled(cc.visibility_scale) for c in cams]
    need = max(1, int(math.ceil(cc.min_pixels * cc.visibility_scale ** 2)))
    ids_now = id_maps_batched(state, small, device)
    changes: list[Change] = []
    touched: set[int] = set()
    for kind, subtle in zip(kinds, subtle_flags):
        for _ in range(cc.max_tries):
            res = apply_change(state, kind, rng, subtle, cats, touched)
            if res is None:
                continue
            new_state, before, after, params = res
            ids_new = ids_now if kind == "surface" else id_maps_batched(new_state, small, device)
            oid = (after or before).id
            seen = ((ids_now == oid) | (ids_new == oid)).reshape(len(cams), -1).sum(1)
            if int((seen >= need).sum()) < cc.min_views:
                continue
            state, ids_now = new_state, ids_new
            touched.add(oid)
            changes.append(Change(round_index, kind, oid, subtle, params, before, after))
            break
        else:
            log.warning("round %d: no visible %s change found after %d tries", round_index, kind, cc.max_tries)
    return state, changes


# ---------------------------------------------------------------------------------------
# distractors
# ---------------------------------------------------------------------------------------
def sample_distractors(config: SynthConfig, state: SiteState, rng: np.random.Generator
                       ) -> tuple[Light, Illumination, list[dict]]:
    """The round's global nuisances: a moved light and the capture conditions."""
    dc = config.distractors
    exposure = float(rng.uniform(*dc.exposure))
    wb = tuple(float(v) for v in 1.0 + rng.uniform(-dc.white_balance, dc.white_balance, 3))
    gamma = float(rng.uniform(*dc.gamma))
    light = state.light
    if light.kind == "point":
        a = rng.uniform(0, 2 * math.pi)
        x = float(np.clip(light.vector[0] + dc.light_move * math.cos(a), -3.8, 3.8))
        y = float(np.clip(light.vector[1] + dc.light_move * math.sin(a), -3.3, 3.3))
        new_light = replace(light, vector=(x, y, light.vector[2]))
    else:
        v = np.asarray(light.vector)
        az, el = math.atan2(v[1], v[0]), math.asin(v[2])
        az += math.radians(dc.light_move * 20 * rng.uniform(0.6, 1.0)) * (1 if rng.random() < 0.5 else -1)
        el = float(np.clip(el + math.radians(rng.uniform(-10, 10)), math.radians(25), math.radians(65)))
        new_light = replace(light, vector=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)))
    illum = Illumination(exposure, wb, gamma, dc.inference_noise)
    distractors = [
        {"kind": "exposure", "value": _r(exposure), "per_view_jitter": _r(dc.per_view_exposure)},
        {"kind": "white_balance", "gains": [_r(v) for v in wb]},
        {"kind": "gamma", "value": _r(gamma)},
        {"kind": "light_moved", "light": light.kind, "from": [_r(v) for v in light.vector],
         "to": [_r(v) for v in new_light.vector]},
        {"kind": "sensor_noise", "sigma": _r(dc.inference_noise)},
    ]
    return new_light, illum, distractors
