"""Exact ray casting of a synthetic site (issue 3; the ground truth behind METHOD.md §6).

Vectorised over pixels with torch (float32, CPU or CUDA): primary rays against every
primitive (boxes, vertical cylinders, spheres; each primitive only over the pixel
rectangle its bounding sphere projects to), nearest hit, Lambertian shading with ambient
+ one light and hard shadows (shadow rays), mip-mapped bilinear textures, s×s
supersampling. A pixel-centre pass gives the exact z-depth and the id of the object
that owns each pixel, from which the change masks are derived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..camera import Camera
from ..io import to_uint8
from .scene import Material, Primitive, SiteState
from .textures import TextureBank

EPS = 1e-4
INF = float("inf")
SKY_HORIZON = (0.78, 0.84, 0.9)
SKY_ZENITH = (0.32, 0.52, 0.85)


# ---------------------------------------------------------------------------------------
# textures on the device: per texture one flat buffer holding all mip levels
# ---------------------------------------------------------------------------------------
class DeviceTextures:
    def __init__(self, bank: TextureBank, device: str = "cpu"):
        self.buffers, self.offsets, self.offsets_f, self.sizes, self.means = [], [], [], [], []
        for img in bank.images:
            levels = [img]
            while levels[-1].shape[0] > 8:
                a = levels[-1]
                levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
            offs, flat, o = [], [], 0
            for lv in levels:
                offs.append(o)
                flat.append(lv.reshape(-1, 3))
                o += lv.shape[0] * lv.shape[1]
            self.buffers.append(torch.from_numpy(np.concatenate(flat)).to(device))
            self.offsets.append(torch.tensor(offs, dtype=torch.long, device=device))
            self.offsets_f.append(torch.tensor(offs, dtype=torch.float32, device=device))
            self.sizes.append(img.shape[0])
            self.means.append(float(img.mean()))

    def sample(self, tex: int, u: torch.Tensor, v: torch.Tensor, footprint: torch.Tensor) -> torch.Tensor:
        """Bilinear lookup with mirrored repeat; u, v in texture repeats; footprint in
        level-0 texels per sample (chooses the mip level). Index arithmetic is done in
        float32 (exact: buffers hold < 2^24 texels)."""
        S = float(self.sizes[tex])
        nlev = len(self.offsets[tex])
        lev = torch.clamp(torch.floor(torch.log2(torch.clamp(footprint, min=1.0))), 0, nlev - 1)
        size = S * torch.exp2(-lev)
        base = self.offsets_f[tex][lev.long()]
        x = u * size - 0.5
        y = v * size - 0.5
        x0, y0 = torch.floor(x), torch.floor(y)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        two = 2.0 * size

        def wrap(i):
            m = i - two * torch.floor(i / two)
            return torch.where(m >= size, two - 1.0 - m, m)

        xa, xb, ya, yb = wrap(x0), wrap(x0 + 1.0), wrap(y0) * size + base, wrap(y0 + 1.0) * size + base
        buf = self.buffers[tex]
        c00 = buf[(ya + xa).long()]
        c01 = buf[(ya + xb).long()]
        c10 = buf[(yb + xa).long()]
        c11 = buf[(yb + xb).long()]
        return (c00 + (c01 - c00) * fx) * (1 - fy) + (c10 + (c11 - c10) * fx) * fy


# ---------------------------------------------------------------------------------------
# ray / primitive intersection (elementwise; origin or direction may be python floats)
# ---------------------------------------------------------------------------------------
def _safe(d):
    """Floats are kept off zero; tensors are left alone (1/0 = ±inf is what the slab test
    wants, and an exactly-zero direction at an exactly-grazing offset has measure zero)."""
    if isinstance(d, float):
        return d if abs(d) > 1e-12 else 1e-12
    return d


def _to_local(p: Primitive, ox, oy, oz, dx, dy, dz, rotate: bool):
    px, py, pz = ox - p.center[0], oy - p.center[1], oz - p.center[2]
    if not rotate or p.yaw == 0.0:
        return px, py, pz, dx, dy, dz
    c, s = math.cos(p.yaw), math.sin(p.yaw)
    return c * px + s * py, -s * px + c * py, pz, c * dx + s * dy, -s * dx + c * dy, dz


def _where_inf(cond, t):
    return torch.where(cond, t, torch.full_like(t, INF))


def _tensor_like(x, ref):
    return x if torch.is_tensor(x) else torch.full_like(ref, x)


def intersect(p: Primitive, ox, oy, oz, dx, dy, dz) -> torch.Tensor:
    """Ray parameter of the first entry into `p` (inf where missed). Directions are unit."""
    ref = next(v for v in (dx, dy, dz, ox, oy, oz) if torch.is_tensor(v))
    if p.shape == "box":
        lx, ly, lz, ex, ey, ez = _to_local(p, ox, oy, oz, dx, dy, dz, True)
        tn, tf = None, None
        for o, d, h in ((lx, ex, p.size[0]), (ly, ey, p.size[1]), (lz, ez, p.size[2])):
            inv = 1.0 / _safe(d)
            t1, t2 = (-h - o) * inv, (h - o) * inv
            t1, t2 = _tensor_like(t1, ref), _tensor_like(t2, ref)
            lo, hi = torch.minimum(t1, t2), torch.maximum(t1, t2)
            tn = lo if tn is None else torch.maximum(tn, lo)
            tf = hi if tf is None else torch.minimum(tf, hi)
        return _where_inf((tn <= tf) & (tn > EPS), tn)
    px, py, pz = ox - p.center[0], oy - p.center[1], oz - p.center[2]
    r = p.size[0]
    if p.shape == "sphere":
        b = px * dx + py * dy + pz * dz
        c = px * px + py * py + pz * pz - r * r
        disc = _tensor_like(b * b - c, ref)
        t = -b - torch.sqrt(torch.clamp(disc, min=0.0))
        return _where_inf((disc >= 0) & (t > EPS), _tensor_like(t, ref))
    # vertical cylinder
    hz = p.size[2]
    a = _tensor_like(dx * dx + dy * dy, ref)
    b = px * dx + py * dy
    c = px * px + py * py - r * r
    disc = _tensor_like(b * b - a * c, ref)
    ts = (-b - torch.sqrt(torch.clamp(disc, min=0.0))) / torch.clamp(a, min=1e-12)
    zs = pz + ts * dz
    side = (disc >= 0) & (a > 1e-12) & (zs.abs() <= hz) & (ts > EPS)
    zc = _tensor_like(dz, ref)
    zc = torch.where(zc > 0, torch.full_like(zc, -hz), torch.full_like(zc, hz))
    tc = (zc - pz) / _safe(_tensor_like(dz, ref))
    xh, yh = px + tc * dx, py + tc * dy
    cap = (xh * xh + yh * yh <= r * r) & (tc > EPS)
    return torch.minimum(_where_inf(side, _tensor_like(ts, ref)), _where_inf(cap, tc))


def surface(p: Primitive, ox, oy, oz, dx, dy, dz, t):
    """World normal (3 tensors) and texture coordinates (u, v in metres) at the hit."""
    lx, ly, lz, ex, ey, ez = _to_local(p, ox, oy, oz, dx, dy, dz, True)
    hx, hy, hz = lx + t * ex, ly + t * ey, lz + t * ez
    zero = torch.zeros_like(t)
    if p.shape == "box":
        a, b, c = p.size
        qx, qy, qz = hx.abs() / a, hy.abs() / b, hz.abs() / c
        fx = (qx >= qy) & (qx >= qz)
        fy = ~fx & (qy >= qz)
        fz = ~fx & ~fy
        nx = torch.where(fx, torch.sign(hx), zero)
        ny = torch.where(fy, torch.sign(hy), zero)
        nz = torch.where(fz, torch.sign(hz), zero)
        # each face gets its own part of the texture
        u = torch.where(fx, hy + 0.37 * torch.sign(hx), torch.where(fy, hx + 0.61 * torch.sign(hy), hx + 0.13))
        v = torch.where(fz, hy + 0.29 * torch.sign(hz), hz)
    elif p.shape == "sphere":
        r = p.size[0]
        nx, ny, nz = hx / r, hy / r, hz / r
        u = torch.atan2(hy, hx) * r
        v = torch.asin(torch.clamp(hz / r, -1, 1)) * r
    else:
        r, hh = p.size[0], p.size[2]
        rad = torch.sqrt(hx * hx + hy * hy)
        capm = (hz.abs() / hh) >= (rad / r)
        nx = torch.where(capm, zero, hx / r)
        ny = torch.where(capm, zero, hy / r)
        nz = torch.where(capm, torch.sign(hz), zero)
        u = torch.where(capm, hx + 0.5, torch.atan2(hy, hx) * r)
        v = torch.where(capm, hy, hz)
    if p.yaw != 0.0:
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        nx, ny = c * nx - s * ny, s * nx + c * ny
    return (nx, ny, nz), u, v


def albedo(tex: DeviceTextures, m: Material, u, v, footprint_m) -> torch.Tensor:
    """N×3 albedo at texture coordinates (metres); footprint_m = sample size in metres."""
    S = tex.sizes[m.tex]
    col = tex.sample(m.tex, u / m.tile + m.offset[0], v / m.tile + m.offset[1], footprint_m * S / m.tile)
    if m.detail_tex >= 0 and m.detail_weight > 0:
        Sd = tex.sizes[m.detail_tex]
        d = tex.sample(m.detail_tex, u / m.detail_tile + 0.31, v / m.detail_tile + 0.17,
                       footprint_m * Sd / m.detail_tile)
        d = d.mean(dim=1, keepdim=True) / tex.means[m.detail_tex]
        col = col * (1 - m.detail_weight + m.detail_weight * d)
    return col * torch.tensor(m.tint, dtype=col.dtype, device=col.device)


# ---------------------------------------------------------------------------------------
# casting
# ---------------------------------------------------------------------------------------
@dataclass
class Rays:
    """A grid (or flat set) of rays; origin components are floats when all rays share one."""

    ox: object
    oy: object
    oz: object
    dx: torch.Tensor
    dy: torch.Tensor
    dz: torch.Tensor
    zscale: torch.Tensor          # z-depth per unit ray length
    pixel_m: torch.Tensor | float  # sample footprint in metres per unit ray length


def camera_rays(cam: Camera, ss: int = 1, device: str = "cpu") -> Rays:
    """Rays of an ss-supersampled grid (H·ss × W·ss); ss = 1 gives pixel centres."""
    H, W = cam.height * ss, cam.width * ss
    u = (torch.arange(W, dtype=torch.float64, device=device) + 0.5) / ss
    v = (torch.arange(H, dtype=torch.float64, device=device) + 0.5) / ss
    xc = ((u - cam.cx) / cam.fx)[None, :].expand(H, W)
    yc = ((v - cam.cy) / cam.fy)[:, None].expand(H, W)
    norm = torch.sqrt(xc * xc + yc * yc + 1.0)
    Rt = torch.as_tensor(cam.R.T, dtype=torch.float64, device=device)
    d = torch.stack([xc, yc, torch.ones_like(xc)], -1) / norm[..., None]
    dw = (d @ Rt.T).to(torch.float32)
    c = cam.center
    return Rays(float(c[0]), float(c[1]), float(c[2]), dw[..., 0].contiguous(), dw[..., 1].contiguous(),
                dw[..., 2].contiguous(), (1.0 / norm).to(torch.float32), 1.0 / (ss * math.sqrt(cam.fx * cam.fy)))


def _screen_rect(p: Primitive, cam: Camera, ss: int):
    """Rows/cols (on the ss grid) that the primitive's bounding sphere can cover, None if
    invisible, or the full grid."""
    H, W = cam.height * ss, cam.width * ss
    r = p.bounding_radius * 1.01 + 1e-3
    pc = cam.R @ np.asarray(p.center) + cam.t
    if pc[2] + r <= 1e-3:
        return None
    if pc[2] - r <= 0.05:
        return (0, H, 0, W)
    xs = [(pc[0] + sx * r) / (pc[2] + sz * r) for sx in (-1, 1) for sz in (-1, 1)]
    ys = [(pc[1] + sy * r) / (pc[2] + sz * r) for sy in (-1, 1) for sz in (-1, 1)]
    c0 = math.floor((cam.fx * min(xs) + cam.cx) * ss) - 1
    c1 = math.ceil((cam.fx * max(xs) + cam.cx) * ss) + 1
    r0 = math.floor((cam.fy * min(ys) + cam.cy) * ss) - 1
    r1 = math.ceil((cam.fy * max(ys) + cam.cy) * ss) + 1
    c0, c1, r0, r1 = max(c0, 0), min(c1, W), max(r0, 0), min(r1, H)
    if c0 >= c1 or r0 >= r1:
        return None
    return (r0, r1, c0, c1)


def _sl(x, rect):
    if rect is None or not torch.is_tensor(x):
        return x
    r0, r1, c0, c1 = rect
    return x[r0:r1, c0:c1]


def nearest_hit(prims: list[Primitive], rays: Rays, rects=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(t, index of the primitive hit or -1) for every ray."""
    t_best = torch.full_like(rays.dx, INF)
    idx = torch.full(rays.dx.shape, -1, dtype=torch.long, device=rays.dx.device)
    for k, p in enumerate(prims):
        rect = None if rects is None else rects[k]
        if rects is not None and rect is None:
            continue
        args = [_sl(a, rect) for a in (rays.ox, rays.oy, rays.oz, rays.dx, rays.dy, rays.dz)]
        t = intersect(p, *args)
        tb = _sl(t_best, rect)
        closer = t < tb
        tb.copy_(torch.where(closer, t, tb))
        ib = _sl(idx, rect)
        ib.copy_(torch.where(closer, torch.full_like(ib, k), ib))
    return t_best, idx


def id_depth(state: SiteState, cam: Camera, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre object ids (int32, 0 = sky) and z-depth (float32, 0 = no surface)."""
    prims = state.primitives()
    rays = camera_rays(cam, 1, device)
    t, idx = nearest_hit(prims, rays, [_screen_rect(p, cam, 1) for p in prims])
    oid = torch.tensor([p.object_id for p in prims] + [0], dtype=torch.int32, device=device)
    ids = oid[idx]          # idx == -1 picks the trailing 0
    depth = torch.where(idx >= 0, t * rays.zscale, torch.zeros_like(t))
    return ids.cpu().numpy(), depth.cpu().numpy().astype(np.float32)


def id_maps_batched(state: SiteState, cams: list[Camera], device: str = "cpu") -> np.ndarray:
    """Pixel-centre object ids of several cameras (V×H×W), cast as one flat batch."""
    prims = state.primitives()
    grids = [camera_rays(c, 1, device) for c in cams]
    rays = Rays(torch.cat([torch.full_like(g.dx, g.ox).reshape(-1) for g in grids]),
                torch.cat([torch.full_like(g.dx, g.oy).reshape(-1) for g in grids]),
                torch.cat([torch.full_like(g.dx, g.oz).reshape(-1) for g in grids]),
                torch.cat([g.dx.reshape(-1) for g in grids]), torch.cat([g.dy.reshape(-1) for g in grids]),
                torch.cat([g.dz.reshape(-1) for g in grids]), None, 0.0)
    _, idx = nearest_hit(prims, rays)
    oid = torch.tensor([p.object_id for p in prims] + [0], dtype=torch.int32, device=device)
    H, W = cams[0].height, cams[0].width
    return oid[idx].reshape(len(cams), H, W).cpu().numpy()


def _pixel_rays(cam: Camera, u: torch.Tensor, v: torch.Tensor, ss: int) -> Rays:
    """Rays through pixel coordinates (u, v) (float64 tensors of any shape)."""
    xc, yc = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    norm = torch.sqrt(xc * xc + yc * yc + 1.0)
    R = cam.R
    dw = [((R[0, i] * xc + R[1, i] * yc + R[2, i]) / norm).to(torch.float32) for i in range(3)]
    c = cam.center
    return Rays(float(c[0]), float(c[1]), float(c[2]), dw[0], dw[1], dw[2], (1.0 / norm).to(torch.float32),
                1.0 / (ss * math.sqrt(cam.fx * cam.fy)))


def _shade(state: SiteState, prims: list[Primitive], tex: DeviceTextures, rays: Rays, t: torch.Tensor,
           idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear colour (N×3) and light visibility (N, 1 = lit) of flat rays with known hits."""
    device = t.device
    n = t.shape[0]
    out = torch.zeros(n, 3, dtype=torch.float32, device=device)
    vis_all = torch.zeros(n, dtype=torch.float32, device=device)
    hit = idx >= 0
    if state.sky:
        miss = torch.nonzero(~hit).squeeze(1)
        if miss.numel():
            e = torch.clamp(rays.dz[miss], 0, 1)[:, None] ** 0.6
            hor = torch.tensor(SKY_HORIZON, device=device)
            zen = torch.tensor(SKY_ZENITH, device=device)
            out[miss] = hor * (1 - e) + zen * e
    hit_rows = torch.nonzero(hit).squeeze(1)
    n_hit = hit_rows.numel()
    if n_hit == 0:
        return out, vis_all
    order_idx = idx[hit_rows]
    N = torch.zeros(n_hit, 3, dtype=torch.float32, device=device)
    A = torch.zeros(n_hit, 3, dtype=torch.float32, device=device)
    th = t[hit_rows]
    dxh, dyh, dzh = rays.dx[hit_rows], rays.dy[hit_rows], rays.dz[hit_rows]
    for k in torch.unique(order_idx).tolist():
        p = prims[k]
        sel = torch.nonzero(order_idx == k).squeeze(1)
        d3 = (dxh[sel], dyh[sel], dzh[sel])
        (nx, ny, nz), u, v = surface(p, rays.ox, rays.oy, rays.oz, *d3, th[sel])
        cosang = torch.clamp((nx * d3[0] + ny * d3[1] + nz * d3[2]).abs(), min=0.25)
        A[sel] = albedo(tex, p.material, u, v, th[sel] * rays.pixel_m / cosang)
        N[sel] = torch.stack([nx, ny, nz], 1)
    X = torch.stack([rays.ox + th * dxh, rays.oy + th * dyh, rays.oz + th * dzh], 1)
    light = state.light
    if light.kind == "point":
        Lv = torch.tensor(light.vector, dtype=torch.float32, device=device) - X
        dist = torch.linalg.norm(Lv, dim=1)
        L = Lv / dist[:, None]
    else:
        L = torch.tensor(light.vector, dtype=torch.float32, device=device).expand(n_hit, 3)
        dist = None
    ndl = torch.clamp((N * L).sum(1), min=0.0)
    lit = torch.nonzero(ndl > 0).squeeze(1)
    vis = torch.zeros(n_hit, dtype=torch.float32, device=device)
    if lit.numel():
        o = X[lit] + N[lit] * 2e-3
        if light.kind == "point":
            l3 = (L[lit, 0], L[lit, 1], L[lit, 2])
            tmax = dist[lit]
        else:
            l3 = tuple(float(v) for v in light.vector)
            tmax = torch.full((lit.numel(),), INF, device=device)
        occluded = shadow_occluded(prims, o, light, l3, tmax)
        vis[lit] = (~occluded).float()
    amb = torch.tensor(light.ambient, dtype=torch.float32, device=device)
    lc = torch.tensor(light.color, dtype=torch.float32, device=device)
    out[hit_rows] = A * (amb + lc * (ndl * vis)[:, None])
    vis_all[hit_rows] = vis
    return out, vis_all


def render_view(state: SiteState, cam: Camera, tex: DeviceTextures, ss: int = 2, device: str = "cpu"
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(linear radiance H×W×3 float32, object ids H×W int32 (0 = sky), z-depth H×W float32 (0 = none)).

    One ray per pixel centre gives ids, depth and the colour of interior pixels; pixels on
    a geometric or shadow edge (their primitive or lit/shadowed state differs from a
    4-neighbour's) are re-rendered with ss×ss rays and averaged (adaptive supersampling:
    textures are already prefiltered by their mip maps)."""
    prims = state.primitives()
    H, W = cam.height, cam.width
    rays = camera_rays(cam, 1, device)
    t, idx = nearest_hit(prims, rays, [_screen_rect(p, cam, 1) for p in prims])
    flat = Rays(rays.ox, rays.oy, rays.oz, rays.dx.reshape(-1), rays.dy.reshape(-1), rays.dz.reshape(-1),
                rays.zscale, rays.pixel_m)
    col, vis = _shade(state, prims, tex, flat, t.reshape(-1), idx.reshape(-1))
    img = col.reshape(H, W, 3)
    if ss > 1:
        key = idx * 2 + (vis.reshape(H, W) > 0.5).long()
        edge = torch.zeros(H, W, dtype=torch.bool, device=device)
        dh = key[:, 1:] != key[:, :-1]
        dv = key[1:, :] != key[:-1, :]
        edge[:, 1:] |= dh
        edge[:, :-1] |= dh
        edge[1:, :] |= dv
        edge[:-1, :] |= dv
        rr, cc = torch.nonzero(edge, as_tuple=True)
        if rr.numel():
            off = (torch.arange(ss, dtype=torch.float64, device=device) + 0.5) / ss
            u = (cc.double()[:, None, None] + off[None, None, :]).expand(-1, ss, ss).reshape(-1)
            v = (rr.double()[:, None, None] + off[None, :, None]).expand(-1, ss, ss).reshape(-1)
            sub = _pixel_rays(cam, u, v, ss)
            ts, idxs = nearest_hit(prims, sub)
            cs, _ = _shade(state, prims, tex, sub, ts, idxs)
            img[rr, cc] = cs.reshape(-1, ss * ss, 3).mean(1)
    oid = torch.tensor([p.object_id for p in prims] + [0], dtype=torch.int32, device=device)
    ids = oid[idx]
    depth = torch.where(idx >= 0, t * rays.zscale, torch.zeros_like(t))
    return img.cpu().numpy(), ids.cpu().numpy(), depth.cpu().numpy().astype(np.float32)


def render_linear(state: SiteState, cam: Camera, tex: DeviceTextures, ss: int = 2,
                  device: str = "cpu") -> np.ndarray:
    """Linear radiance image H×W×3 (float32) of the site seen by `cam`."""
    return render_view(state, cam, tex, ss, device)[0]


def _basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = v / np.linalg.norm(v)
    a = np.array([1.0, 0.0, 0.0]) if abs(v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(v, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(v, e1)


def shadow_occluded(prims: list[Primitive], o: torch.Tensor, light, l3, tmax: torch.Tensor) -> torch.Tensor:
    """Any-hit test of shadow rays (origins o, M×3, towards the light) against the casters.

    Rays are sorted by a coordinate of the line they lie on (sun: position across the
    light direction; point light: direction seen from the light) so that each caster is
    only tested against the contiguous band of rays whose line can meet its bounding
    sphere, and within the band only against those that pass a second, cross-band test."""
    dev = o.device
    M = o.shape[0]
    if light.kind == "sun":
        e1, e2 = _basis(np.asarray(light.vector, np.float64))
        ka, kb = o @ torch.tensor(e1, dtype=o.dtype, device=dev), o @ torch.tensor(e2, dtype=o.dtype, device=dev)
    else:
        Lp = torch.tensor(light.vector, dtype=o.dtype, device=dev)
        u = o - Lp
        u = u / torch.linalg.norm(u, dim=1, keepdim=True)
        spread = u.std(0).cpu().numpy()
        ax = np.argsort(spread)[::-1]
        e1, e2 = np.eye(3)[ax[0]], np.eye(3)[ax[1]]
        ka, kb = u[:, ax[0]], u[:, ax[1]]
    ka_sorted, order = torch.sort(ka)
    kb_s = kb[order]
    o_s = o[order]
    l_s = tuple(v[order] if torch.is_tensor(v) else v for v in l3)
    tmax_s = tmax[order]
    occ = torch.zeros(M, dtype=torch.bool, device=dev)
    for p in prims:
        if not p.casts_shadow:
            continue
        c = np.asarray(p.center, np.float64)
        r = p.bounding_radius * 1.01 + 1e-3
        if light.kind == "sun":
            ca, cb, w = float(c @ e1), float(c @ e2), r
        else:
            D = float(np.linalg.norm(c - np.asarray(light.vector)))
            if D <= r:
                ca, cb, w = 0.0, 0.0, 3.0   # light inside the bounding sphere: every ray
            else:
                ch = (c - np.asarray(light.vector)) / D
                w = 2.0 * math.sin(0.5 * math.asin(min(r / D, 1.0))) + 1e-4
                ca, cb = float(ch @ e1), float(ch @ e2)
        i0 = int(torch.searchsorted(ka_sorted, torch.tensor([ca - w], dtype=o.dtype, device=dev)))
        i1 = int(torch.searchsorted(ka_sorted, torch.tensor([ca + w], dtype=o.dtype, device=dev)))
        if i1 <= i0:
            continue
        band = torch.nonzero((kb_s[i0:i1] - cb).abs() <= w).squeeze(1) + i0
        band = band[~occ[band]]
        if band.numel() == 0:
            continue
        ts = intersect(p, o_s[band, 0], o_s[band, 1], o_s[band, 2],
                       *(v[band] if torch.is_tensor(v) else v for v in l_s))
        occ[band] |= ts < tmax_s[band]
    out = torch.zeros(M, dtype=torch.bool, device=dev)
    out[order] = occ
    return out


@dataclass(frozen=True)
class Illumination:
    """Image-formation conditions of one view: the global distractors."""

    exposure: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    noise_sigma: float = 0.0


def expose(linear: np.ndarray, illum: Illumination, rng: np.random.Generator | None = None) -> np.ndarray:
    """Linear radiance → 8-bit sRGB-like image with exposure, white balance, gamma and noise."""
    x = linear * (illum.exposure * np.asarray(illum.white_balance, np.float32))
    x = np.clip(x, 0.0, 1.0) ** (illum.gamma / 2.2)
    if illum.noise_sigma > 0 and rng is not None:
        x = x + rng.normal(0.0, illum.noise_sigma, x.shape).astype(np.float32)
    return to_uint8(x)


def change_mask(pre: SiteState, post: SiteState, cam: Camera, changed: set[int] | None = None,
                device: str = "cpu") -> np.ndarray:
    """Ground-truth change mask (bool H×W): pixels whose first-hit surface belongs to a
    changed object in the pre- or the post-change state (`changed` defaults to the state diff)."""
    from .scene import changed_object_ids

    ids_set = changed_object_ids(pre, post) if changed is None else changed
    if not ids_set:
        return np.zeros((cam.height, cam.width), bool)
    ids = np.array(sorted(ids_set))
    a, _ = id_depth(pre, cam, device)
    b, _ = id_depth(post, cam, device)
    return np.isin(a, ids) | np.isin(b, ids)
