"""The `tiles` backend: the common pure-PyTorch design, kept as a benchmark baseline.

Gaussians are binned into 16×16-pixel tiles, every tile gets a depth-sorted list padded
to the longest list, and each batch of tiles is composited densely (pixels × list
length) with a cumulative product. Exact with respect to the 3DGS rules, but it pays
for every padded slot and every (pixel, Gaussian) slot of a tile whether or not the
Gaussian reaches that pixel — the cost the packed-pairs backend avoids.
"""

from __future__ import annotations

import torch

from ..camera import Camera
from ..gaussians import Gaussians
from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN, pixel_extent, project, screen_radius
from .types import RenderOutput

TILE = 16
MAX_SLOTS_PER_BATCH = 4_000_000


def rasterize_tiles(gaussians: Gaussians, camera: Camera, sh_degree=None, background=None,
                    override_color=None, near: float = 0.01) -> RenderOutput:
    proj = project(gaussians, camera, sh_degree, override_color, near)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    W, H = camera.width, camera.height
    tw, th = (W + TILE - 1) // TILE, (H + TILE - 1) // TILE
    device, dtype = means2d.device, means2d.dtype
    N = len(gaussians)
    with torch.no_grad():
        ex, ey = pixel_extent(proj)
        mx, my = means2d[:, 0], means2d[:, 1]
        tx0 = torch.floor((mx - ex) / TILE).clamp(0, tw - 1)
        tx1 = torch.floor((mx + ex) / TILE).clamp(0, tw - 1)
        ty0 = torch.floor((my - ey) / TILE).clamp(0, th - 1)
        ty1 = torch.floor((my + ey) / TILE).clamp(0, th - 1)
        ok = proj.valid & (mx + ex >= 0) & (mx - ex <= W) & (my + ey >= 0) & (my - ey <= H)
        ok &= torch.isfinite(tx0) & torch.isfinite(tx1) & torch.isfinite(ty0) & torch.isfinite(ty1)
        order = torch.nonzero(ok).squeeze(1)
        order = order[torch.argsort(proj.depth[order], stable=True)]
        bw = (tx1 - tx0 + 1)[order].long()
        bh = (ty1 - ty0 + 1)[order].long()
        cnt = bw * bh
        local = torch.repeat_interleave(torch.arange(len(order), device=device), cnt)
        off = torch.arange(int(cnt.sum()), device=device) - (torch.cumsum(cnt, 0) - cnt)[local]
        tile = (ty0[order].long()[local] + off // bw[local]) * tw + tx0[order].long()[local] + off % bw[local]
        gid = order[local]
        tile, perm = torch.sort(tile, stable=True)
        gid = gid[perm]
        n_tiles = tw * th
        per_tile = torch.bincount(tile, minlength=n_tiles)
        L = max(int(per_tile.max()) if len(tile) else 0, 1)
        slot = torch.arange(len(tile), device=device) - (torch.cumsum(per_tile, 0) - per_tile)[tile]
        lists = torch.full((n_tiles, L), N, dtype=torch.long, device=device)  # N = padding
        lists[tile, slot] = gid
    # Padding row N: a Gaussian that contributes nothing.
    m2 = torch.cat([means2d, torch.zeros(1, 2, dtype=dtype, device=device)])
    conic = torch.cat([proj.conic, torch.zeros(1, 3, dtype=dtype, device=device)])
    opac = torch.cat([proj.opacity * proj.valid, torch.zeros(1, dtype=dtype, device=device)])
    col = torch.cat([proj.color, torch.zeros(1, proj.color.shape[1], dtype=dtype, device=device)])
    z = torch.cat([proj.depth, torch.zeros(1, dtype=dtype, device=device)])
    C = col.shape[1]
    ly, lx = torch.meshgrid(torch.arange(TILE, device=device), torch.arange(TILE, device=device), indexing="ij")
    ly, lx = ly.reshape(-1), lx.reshape(-1)
    out_c, out_a, out_d, n_pairs = [], [], [], 0
    batch = max(1, MAX_SLOTS_PER_BATCH // (TILE * TILE * L))
    for t0 in range(0, n_tiles, batch):
        tiles_b = torch.arange(t0, min(n_tiles, t0 + batch), device=device)
        px = (tiles_b % tw)[:, None] * TILE + lx          # B×256
        py = (tiles_b // tw)[:, None] * TILE + ly
        idx = lists[tiles_b]                               # B×L
        m = m2[idx]                                        # B×L×2
        dx = px[:, :, None].to(dtype) + 0.5 - m[:, None, :, 0]
        dy = py[:, :, None].to(dtype) + 0.5 - m[:, None, :, 1]
        a, b, c = conic[idx].unbind(-1)
        power = -0.5 * (a[:, None] * dx * dx + c[:, None] * dy * dy) - b[:, None] * dx * dy
        alpha = (opac[idx][:, None] * torch.exp(power)).clamp_max(ALPHA_MAX)
        alpha = torch.where((alpha >= ALPHA_MIN) & (power <= 0), alpha, torch.zeros_like(alpha))
        one_m = 1 - alpha
        T_incl = torch.cumprod(one_m, -1)
        T_excl = torch.cat([torch.ones_like(T_incl[..., :1]), T_incl[..., :-1]], -1)
        live = (T_incl >= T_MIN).to(dtype)
        live = torch.cumprod(live, -1)                     # stop at the first failing slot
        w = alpha * T_excl * live
        n_pairs += int((w > 0).sum())
        out_c.append(torch.einsum("bpl,blc->bpc", w, col[idx]))
        out_a.append(w.sum(-1))
        out_d.append((w * z[idx][:, None]).sum(-1))
    # Scatter tile pixels back into the image, dropping the tiles' overhang.
    px_all = (torch.arange(n_tiles, device=device) % tw)[:, None] * TILE + lx
    py_all = (torch.arange(n_tiles, device=device) // tw)[:, None] * TILE + ly
    inside = ((px_all < W) & (py_all < H)).reshape(-1)
    flat = (py_all * W + px_all).reshape(-1)[inside]
    color = torch.zeros(H * W, C, dtype=dtype, device=device).index_copy(0, flat, torch.cat(out_c).reshape(-1, C)[inside])
    alpha_img = torch.zeros(H * W, dtype=dtype, device=device).index_copy(0, flat, torch.cat(out_a).reshape(-1)[inside])
    depth = torch.zeros(H * W, dtype=dtype, device=device).index_copy(0, flat, torch.cat(out_d).reshape(-1)[inside])
    if background is not None:
        color = color + (1 - alpha_img)[:, None] * background.to(dtype).to(device)
    with torch.no_grad():
        radii = torch.where(ok, screen_radius(proj), torch.zeros_like(proj.depth)).to(torch.int32)
    return RenderOutput(color.reshape(H, W, C), alpha_img.reshape(H, W), depth.reshape(H, W),
                        radii, ok.clone(), means2d, n_pairs)
