"""Procedural inspection sites: solids, materials, lights and the site state (issue 3).

A site is an immutable `SiteState`: a tuple of `SceneObject`s (each a rigid group of
box / cylinder / sphere parts with textured Lambertian materials, posed by a position
and a yaw about world +z), one light (indoor point light or outdoor sun) and, outdoors,
a sky. The static shell (floor, walls, ground, fences, trees) never changes; movable
objects are what inspection rounds add, remove, move and repaint (METHOD.md §0).
World frame: metres, +z up, ground/floor at z = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from .presets import SynthConfig
from .textures import OBJECT_KINDS, TextureBank, TextureBankBuilder

Shape = Literal["box", "cylinder", "sphere"]


@dataclass(frozen=True)
class Material:
    """Lambertian albedo = texture(uv / tile + offset) × tint (× detail texture)."""

    tex: int
    tile: float = 1.0                       # metres per texture repeat
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset: tuple[float, float] = (0.0, 0.0)
    detail_tex: int = -1
    detail_tile: float = 0.5
    detail_weight: float = 0.0

    def to_dict(self) -> dict:
        return {"tex": self.tex, "tile": _r(self.tile), "tint": [_r(v) for v in self.tint],
                "offset": [_r(v) for v in self.offset], "detail_tex": self.detail_tex,
                "detail_tile": _r(self.detail_tile), "detail_weight": _r(self.detail_weight)}


@dataclass(frozen=True)
class Part:
    """One solid in its object's frame. size: box half-extents, cylinder (r, r, half-height)
    with a vertical axis, sphere (r, r, r)."""

    shape: Shape
    offset: tuple[float, float, float]
    size: tuple[float, float, float]
    material: Material
    yaw: float = 0.0


@dataclass(frozen=True)
class Primitive:
    """A part placed in the world (what the ray caster consumes)."""

    shape: Shape
    center: tuple[float, float, float]
    yaw: float
    size: tuple[float, float, float]
    material: Material
    object_id: int
    casts_shadow: bool

    @property
    def bounding_radius(self) -> float:
        a, b, c = self.size
        if self.shape == "box":
            return math.sqrt(a * a + b * b + c * c)
        if self.shape == "cylinder":
            return math.sqrt(a * a + c * c)
        return a


@dataclass(frozen=True)
class SceneObject:
    id: int
    name: str
    category: str
    position: tuple[float, float, float]
    yaw: float
    parts: tuple[Part, ...]
    static: bool = False
    casts_shadow: bool = True
    small: bool = False                     # a small object: its changes count as subtle

    def primitives(self) -> list[Primitive]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        out = []
        for p in self.parts:
            ox, oy, oz = p.offset
            center = (self.position[0] + c * ox - s * oy, self.position[1] + s * ox + c * oy,
                      self.position[2] + oz)
            out.append(Primitive(p.shape, center, self.yaw + p.yaw, p.size, p.material, self.id,
                                 self.casts_shadow))
        return out

    @property
    def footprint(self) -> float:
        """Radius of a vertical cylinder about `position` that holds the object."""
        r = 0.0
        for p in self.parts:
            ext = math.hypot(p.size[0], p.size[1]) if p.shape == "box" else p.size[0]
            r = max(r, math.hypot(p.offset[0], p.offset[1]) + ext)
        return r

    def aabb(self) -> tuple[list[float], list[float]]:
        """Axis-aligned world box (min, max) of the object."""
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for pr in self.primitives():
            a, b, h = pr.size
            if pr.shape == "box":
                c, s = abs(math.cos(pr.yaw)), abs(math.sin(pr.yaw))
                ext = np.array([c * a + s * b, s * a + c * b, h])
            else:
                ext = np.array([a, a, h])
            lo = np.minimum(lo, np.array(pr.center) - ext)
            hi = np.maximum(hi, np.array(pr.center) + ext)
        return [_r(v) for v in lo], [_r(v) for v in hi]

    def to_dict(self) -> dict:
        lo, hi = self.aabb()
        return {"id": self.id, "name": self.name, "category": self.category,
                "position": [_r(v) for v in self.position], "yaw_deg": _r(math.degrees(self.yaw)),
                "aabb_min": lo, "aabb_max": hi, "static": self.static,
                "materials": [p.material.to_dict() for p in self.parts],
                "parts": [{"shape": p.shape, "offset": [_r(v) for v in p.offset],
                           "size": [_r(v) for v in p.size], "yaw_deg": _r(math.degrees(p.yaw))}
                          for p in self.parts]}


@dataclass(frozen=True)
class Light:
    """`point`: position in metres; `sun`: unit direction towards the sun."""

    kind: Literal["point", "sun"]
    vector: tuple[float, float, float]
    color: tuple[float, float, float] = (0.72, 0.7, 0.66)
    ambient: tuple[float, float, float] = (0.3, 0.31, 0.33)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "vector": [_r(v) for v in self.vector],
                "color": [_r(v) for v in self.color], "ambient": [_r(v) for v in self.ambient]}


@dataclass(frozen=True)
class Region:
    """Where movable objects may stand: a disc (cx, cy, r) or a rectangle (x0, y0, x1, y1)."""

    kind: Literal["disc", "rect"]
    params: tuple[float, ...]

    def contains(self, x: float, y: float, r: float) -> bool:
        if self.kind == "disc":
            cx, cy, rad = self.params
            return math.hypot(x - cx, y - cy) + r <= rad
        x0, y0, x1, y1 = self.params
        return x0 + r <= x <= x1 - r and y0 + r <= y <= y1 - r

    def sample(self, rng: np.random.Generator) -> tuple[float, float]:
        if self.kind == "disc":
            cx, cy, rad = self.params
            a, u = rng.uniform(0, 2 * math.pi), math.sqrt(rng.random()) * rad
            return cx + u * math.cos(a), cy + u * math.sin(a)
        x0, y0, x1, y1 = self.params
        return float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))


@dataclass(frozen=True)
class SiteState:
    """The whole site at one moment of the campaign."""

    objects: tuple[SceneObject, ...]
    light: Light
    sky: bool
    region: Region
    target: tuple[float, float, float]      # the scene centre cameras look at
    object_textures: tuple[int, ...] = field(default=())   # texture ids movable objects draw from
    id_floor: int = 0                       # highest id ever used: ids are never reused

    def primitives(self) -> list[Primitive]:
        return [p for o in self.objects for p in o.primitives()]

    def by_id(self) -> dict[int, SceneObject]:
        return {o.id: o for o in self.objects}

    @property
    def movable(self) -> list[SceneObject]:
        return [o for o in self.objects if not o.static]

    def next_id(self) -> int:
        return max(max(o.id for o in self.objects), self.id_floor) + 1

    def with_objects(self, objects) -> "SiteState":
        objects = tuple(sorted(objects, key=lambda o: o.id))
        floor = max([self.id_floor] + [o.id for o in self.objects] + [o.id for o in objects])
        return replace(self, objects=objects, id_floor=floor)

    def fits(self, obj: SceneObject, ignore: int | None = None, margin: float = 0.08) -> bool:
        """True when `obj` stands inside the region without touching another movable object."""
        x, y, _ = obj.position
        if not self.region.contains(x, y, obj.footprint):
            return False
        for o in self.movable:
            if o.id in (obj.id, ignore):
                continue
            if math.hypot(o.position[0] - x, o.position[1] - y) < o.footprint + obj.footprint + margin:
                return False
        return True


def changed_object_ids(pre: SiteState, post: SiteState) -> set[int]:
    """Ids of objects added, removed, or whose geometry or material differ between two states.

    The light, sky and capture conditions are not objects: they can never be flagged."""
    a, b = pre.by_id(), post.by_id()
    ids = set(a) ^ set(b)
    ids |= {i for i in set(a) & set(b) if a[i] != b[i]}
    return ids


def _r(v: float) -> float:
    return round(float(v), 6)


# ---------------------------------------------------------------------------------------
# the catalogue of movable objects
# ---------------------------------------------------------------------------------------
INDOOR_CATEGORIES = ("crate", "table", "cabinet", "bin", "ball", "stool", "stack")
OUTDOOR_CATEGORIES = ("planter", "bench", "crate", "boulder", "bollard", "barrel", "stack")
SMALL_CATEGORIES = ("ball", "bollard")


def random_material(rng: np.random.Generator, textures: tuple[int, ...], tile=(0.5, 1.1)) -> Material:
    tint = tuple(float(v) for v in rng.uniform(0.75, 1.15, 3))
    return Material(int(rng.choice(textures)), float(rng.uniform(*tile)), tint,
                    (float(rng.random()), float(rng.random())))


def make_object(category: str, obj_id: int, xy: tuple[float, float], yaw: float, rng: np.random.Generator,
                textures: tuple[int, ...]) -> SceneObject:
    """A movable object of `category` standing on the ground at `xy`."""
    U = rng.uniform
    m = lambda: random_material(rng, textures)  # noqa: E731
    if category == "crate":
        a, b, h = U(0.2, 0.45), U(0.2, 0.45), U(0.15, 0.4)
        parts = [Part("box", (0, 0, h), (a, b, h), m())]
    elif category == "table":
        a, b, hgt = U(0.4, 0.7), U(0.3, 0.5), U(0.65, 0.78)
        top, leg = m(), m()
        parts = [Part("box", (0, 0, hgt - 0.03), (a, b, 0.03), top)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(Part("box", (sx * (a - 0.06), sy * (b - 0.06), (hgt - 0.06) / 2),
                                  (0.035, 0.035, (hgt - 0.06) / 2), leg))
    elif category == "cabinet":
        a, b, h = U(0.3, 0.5), U(0.2, 0.3), U(0.5, 0.9)
        parts = [Part("box", (0, 0, h), (a, b, h), m())]
    elif category in ("bin", "barrel"):
        r, h = U(0.15, 0.3), U(0.2, 0.45)
        parts = [Part("cylinder", (0, 0, h), (r, r, h), m())]
    elif category == "ball":
        r = U(0.1, 0.2)
        parts = [Part("sphere", (0, 0, r), (r, r, r), m())]
    elif category == "stool":
        r, h = U(0.16, 0.22), U(0.4, 0.5)
        parts = [Part("cylinder", (0, 0, h), (r, r, 0.035), m()),
                 Part("cylinder", (0, 0, (h - 0.035) / 2), (0.04, 0.04, (h - 0.035) / 2), m())]
    elif category == "stack":
        a, b, h1 = U(0.25, 0.4), U(0.25, 0.4), U(0.15, 0.25)
        a2, b2, h2 = a * U(0.6, 0.9), b * U(0.6, 0.9), U(0.1, 0.2)
        parts = [Part("box", (0, 0, h1), (a, b, h1), m()),
                 Part("box", (U(-0.05, 0.05), U(-0.05, 0.05), 2 * h1 + h2), (a2, b2, h2), m(), U(-0.5, 0.5))]
    elif category == "planter":
        r, h = U(0.25, 0.45), U(0.2, 0.35)
        rb = r * U(0.9, 1.2)
        parts = [Part("cylinder", (0, 0, h), (r, r, h), m()),
                 Part("sphere", (0, 0, 2 * h + rb * 0.55), (rb, rb, rb), random_material(rng, textures, (0.3, 0.6)))]
    elif category == "bench":
        a, b, hgt = U(0.7, 1.0), U(0.18, 0.25), U(0.42, 0.48)
        seat, side = m(), m()
        parts = [Part("box", (0, 0, hgt - 0.04), (a, b, 0.04), seat)]
        for sx in (-1, 1):
            parts.append(Part("box", (sx * (a - 0.08), 0, (hgt - 0.08) / 2), (0.04, b, (hgt - 0.08) / 2), side))
    elif category == "boulder":
        r = U(0.3, 0.55)
        parts = [Part("sphere", (0, 0, r * 0.6), (r, r, r), m())]
    elif category == "bollard":
        r, h = U(0.08, 0.12), U(0.35, 0.5)
        parts = [Part("cylinder", (0, 0, h), (r, r, h), m())]
    else:  # pragma: no cover - catalogue names are internal
        raise ValueError(f"unknown object category {category!r}")
    return SceneObject(obj_id, f"{category}_{obj_id}", category, (float(xy[0]), float(xy[1]), 0.0), float(yaw),
                       tuple(parts), small=category in SMALL_CATEGORIES)


def place_new_object(state: SiteState, category: str, rng: np.random.Generator, tries: int = 60) -> SceneObject | None:
    """A new object of `category` at a free spot of the region, or None."""
    oid = state.next_id()
    for _ in range(tries):
        xy = state.region.sample(rng)
        obj = make_object(category, oid, xy, rng.uniform(0, 2 * math.pi), rng, state.object_textures)
        if state.fits(obj):
            return obj
    return None


# ---------------------------------------------------------------------------------------
# site layouts
# ---------------------------------------------------------------------------------------
def _slab(obj_id, name, center, half, material, static=True, casts_shadow=True, yaw=0.0, category="shell"):
    return SceneObject(obj_id, name, category, center, yaw, (Part("box", (0, 0, 0), half, material),),
                       static=static, casts_shadow=casts_shadow)


def build_site(config: SynthConfig, rng: np.random.Generator) -> tuple[SiteState, TextureBank]:
    """The initial site (round 0) of a preset, with its texture bank."""
    tb = TextureBankBuilder(rng)
    pool_kinds = list(rng.permutation(OBJECT_KINDS))
    object_textures = tuple(tb.add(k, 256) for k in pool_kinds[:20])
    if config.site == "indoor":
        state = _indoor(config, rng, tb, object_textures)
    else:
        state = _outdoor(config, rng, tb, object_textures)
    n = int(rng.integers(config.changes.n_objects[0], config.changes.n_objects[1] + 1))
    cats = INDOOR_CATEGORIES if config.site == "indoor" else OUTDOOR_CATEGORIES
    objects = list(state.objects)
    for i in range(n * 3):
        if len(objects) - len(state.objects) >= n:
            break
        cat = cats[i % len(cats)] if i < len(cats) else str(rng.choice(cats))
        obj = place_new_object(state.with_objects(objects), cat, rng)
        if obj is not None:
            objects.append(obj)
    return state.with_objects(objects), tb.build()


def _indoor(config: SynthConfig, rng, tb: TextureBankBuilder, object_textures) -> SiteState:
    big = config.capture.large_texture
    hx, hy, hz = 4.5, 4.0, 3.0
    floor = Material(tb.add(str(rng.choice(["wood", "tiles", "stones"])), big), 4.5,
                     detail_tex=tb.add("gray:gravel", 256), detail_tile=0.7, detail_weight=0.35)
    ceiling = Material(tb.add("noise", 512), 4.0)
    wall_kinds = ["gray:brick", "stones", "noise", "gray:brick"]
    rng.shuffle(wall_kinds)
    objs, oid = [], 1
    objs.append(_slab(oid, "floor", (0, 0, -0.05), (hx + 0.3, hy + 0.3, 0.05), floor, casts_shadow=False))
    oid += 1
    objs.append(_slab(oid, "ceiling", (0, 0, hz + 0.05), (hx + 0.3, hy + 0.3, 0.05), ceiling, casts_shadow=False))
    oid += 1
    walls = [((0, hy + 0.05, hz / 2), (hx + 0.2, 0.05, hz / 2)), ((0, -hy - 0.05, hz / 2), (hx + 0.2, 0.05, hz / 2)),
             ((hx + 0.05, 0, hz / 2), (0.05, hy + 0.2, hz / 2)), ((-hx - 0.05, 0, hz / 2), (0.05, hy + 0.2, hz / 2))]
    for (c, h), kind in zip(walls, wall_kinds):
        mat = Material(tb.add(kind, big), 5.0, tuple(float(v) for v in rng.uniform(0.8, 1.1, 3)),
                       detail_tex=tb.add("noise", 256), detail_tile=0.9, detail_weight=0.3)
        objs.append(_slab(oid, f"wall_{oid}", c, h, mat, casts_shadow=False))
        oid += 1
    # posters and shelves on the walls: rich static texture for SfM
    photos = ["photo:astronaut", "photo:coffee", "photo:chelsea", "photo:rocket", "photo:hubble_deep_field",
              "photo:immunohistochemistry", "photo:colorwheel", "photo:cat"]
    rng.shuffle(photos)
    wall_spots = []
    for x in np.linspace(-hx + 1.0, hx - 1.0, 4):
        wall_spots += [("+y", float(x)), ("-y", float(x))]
    for y in np.linspace(-hy + 1.2, hy - 1.2, 3):
        wall_spots += [("+x", float(y)), ("-x", float(y))]
    order = rng.permutation(len(wall_spots))
    for k, si in enumerate(order[:14]):
        side, u = wall_spots[si]
        kind = photos[k % len(photos)] if k % 2 == 0 else str(rng.choice(["books", "noise", "stones", "wood"]))
        if k % 2 == 0:   # poster
            w, h, z = rng.uniform(0.35, 0.6), rng.uniform(0.3, 0.5), rng.uniform(1.3, 2.1)
            d = 0.015
            mat = Material(tb.add(kind, 256), 2 * max(w, h), offset=(0.0, 0.0))
            name = f"poster_{oid}"
        else:            # a shelf unit standing against the wall
            w, h, d = rng.uniform(0.4, 0.8), rng.uniform(0.6, 1.0), rng.uniform(0.15, 0.25)
            z = h
            mat = Material(tb.add(kind, 256), 2 * max(w, h))
            name = f"shelf_{oid}"
        if side in ("+y", "-y"):
            sgn = 1 if side == "+y" else -1
            c, half = (u, sgn * (hy - d), z), (w, d, h)
        else:
            sgn = 1 if side == "+x" else -1
            c, half = (sgn * (hx - d), u, z), (d, w, h)
        objs.append(_slab(oid, name, c, half, mat, category=name.split("_")[0]))
        oid += 1
    if config.mode == "360":
        region, target = Region("disc", (0.0, 0.0, 1.8)), (0.0, 0.0, 0.5)
        light = (1.3, -0.9, hz - 0.25)
    else:
        region, target = Region("rect", (-2.8, -0.4, 2.8, 3.3)), (0.0, 1.4, 0.5)
        light = (1.6, 0.2, hz - 0.25)
    return SiteState(tuple(objs), Light("point", light), False, region, target, object_textures)


def _outdoor(config: SynthConfig, rng, tb: TextureBankBuilder, object_textures) -> SiteState:
    big = config.capture.large_texture
    half = 12.0
    ground = Material(tb.add("gray:grass", big), 9.0, (0.75, 1.0, 0.65),
                      detail_tex=tb.add("gray:gravel", 256), detail_tile=1.3, detail_weight=0.4)
    objs, oid = [], 1
    objs.append(_slab(oid, "ground", (0, 0, -0.05), (30.0, 30.0, 0.05), ground, casts_shadow=False))
    oid += 1
    fence_h = float(rng.uniform(1.1, 1.6))
    for side in range(4):
        mat = Material(tb.add(str(rng.choice(["gray:brick", "stones", "wood"])), big), 6.0,
                       tuple(float(v) for v in rng.uniform(0.8, 1.1, 3)),
                       detail_tex=tb.add("noise", 256), detail_tile=1.0, detail_weight=0.3)
        if side < 2:
            c, h = (0, (1 if side == 0 else -1) * half, fence_h / 2), (half, 0.1, fence_h / 2)
        else:
            c, h = ((1 if side == 2 else -1) * half, 0, fence_h / 2), (0.1, half, fence_h / 2)
        objs.append(_slab(oid, f"fence_{oid}", c, h, mat))
        oid += 1
    # trees and sheds near the fence: static landmarks
    bark, leaves = tb.add("wood", 256), tb.add("noise", 256)
    for k in range(10):
        a = 2 * math.pi * (k + rng.uniform(0.2, 0.8)) / 10
        rad = rng.uniform(9.8, 11.0)
        x, y = rad * math.cos(a) * 1.05, rad * math.sin(a) * 1.05
        x, y = float(np.clip(x, -11.2, 11.2)), float(np.clip(y, -11.2, 11.2))
        if k % 3 == 2:   # shed
            mat = Material(tb.add(str(rng.choice(["wood", "gray:brick", "tiles"])), 256), 2.5)
            a2, b2, h2 = rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0), rng.uniform(0.8, 1.3)
            objs.append(SceneObject(oid, f"shed_{oid}", "shed", (x, y, 0.0), float(rng.uniform(0, 6.28)),
                                    (Part("box", (0, 0, h2), (a2, b2, h2), mat),), static=True))
        else:            # tree
            h2, rc = rng.uniform(1.0, 1.6), rng.uniform(0.9, 1.4)
            tint = tuple(float(v) for v in rng.uniform([0.5, 0.8, 0.4], [0.8, 1.1, 0.7]))
            objs.append(SceneObject(oid, f"tree_{oid}", "tree", (x, y, 0.0), float(rng.uniform(0, 6.28)),
                                    (Part("cylinder", (0, 0, h2), (0.15, 0.15, h2), Material(bark, 1.0)),
                                     Part("sphere", (0, 0, 2 * h2 + rc * 0.7), (rc, rc, rc),
                                          Material(leaves, 1.5, tint))), static=True))
        oid += 1
    az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(35, 55))
    sun = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
    if config.mode == "360":
        region, target = Region("disc", (0.0, 0.0, 3.6)), (0.0, 0.0, 0.4)
    else:
        region, target = Region("rect", (-4.0, -0.3, 4.0, 4.5)), (0.0, 2.0, 0.3)
    light = Light("sun", sun, color=(0.8, 0.77, 0.7), ambient=(0.3, 0.33, 0.38))
    return SiteState(tuple(objs), light, True, region, target, object_textures)
