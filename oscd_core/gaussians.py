"""The Gaussian set of 3D Gaussian Splatting: parameters, activations, SH, PLY I/O.

Parameters follow Kerbl et al. 2023 (METHOD.md §1): means, log-scales, quaternions
(w, x, y, z), opacity logits and SH coefficients up to degree 3, plus a stable int64
id per Gaussian so a campaign's history can say which primitives changed. PLY files
use the INRIA layout, so splats load in the original code and in common viewers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from .camera import rotmat_to_quat
from .errors import InputError

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
      -1.0925484305920792, 0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
      -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def rgb_to_sh(rgb: torch.Tensor) -> torch.Tensor:
    return (rgb - 0.5) / C0


def sh_to_rgb(sh0: torch.Tensor) -> torch.Tensor:
    return sh0 * C0 + 0.5


def num_sh_bases(degree: int) -> int:
    return (degree + 1) ** 2


def eval_sh(sh: torch.Tensor, dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """Evaluate real SH of `degree` (≤ 3). sh: N×K×3, dirs: N×3 unit → N×3 (before +0.5)."""
    out = C0 * sh[:, 0]
    if degree < 1:
        return out
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    out = out - C1 * y * sh[:, 1] + C1 * z * sh[:, 2] - C1 * x * sh[:, 3]
    if degree < 2:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (out + C2[0] * xy * sh[:, 4] + C2[1] * yz * sh[:, 5]
           + C2[2] * (2.0 * zz - xx - yy) * sh[:, 6] + C2[3] * xz * sh[:, 7]
           + C2[4] * (xx - yy) * sh[:, 8])
    if degree < 3:
        return out
    return (out + C3[0] * y * (3 * xx - yy) * sh[:, 9] + C3[1] * xy * z * sh[:, 10]
            + C3[2] * y * (4 * zz - xx - yy) * sh[:, 11]
            + C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
            + C3[4] * x * (4 * zz - xx - yy) * sh[:, 13]
            + C3[5] * z * (xx - yy) * sh[:, 14] + C3[6] * x * (xx - 3 * yy) * sh[:, 15])


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """N×4 quaternions (w, x, y, z), not necessarily unit → N×3×3 rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(-1, 3, 3)


def _quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of N×4 (w, x, y, z) quaternions: the rotation b, then a."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _rotate_sh(sh: torch.Tensor, R: torch.Tensor, degree: int) -> torch.Tensor:
    """SH coefficients of colours turned with the Gaussian by R: c'(d) = c(Rᵀd) for every direction d.
    Each band maps into itself, so one K×K matrix fitted by least squares on 512 sampled directions is
    exact (up to float error)."""
    if degree < 1:
        return sh.clone()
    k = num_sh_bases(degree)
    dirs = torch.randn(512, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    dirs = dirs / dirs.norm(dim=1, keepdim=True)
    eye = torch.eye(k, dtype=torch.float64)[None, :, :, None].expand(512, k, k, 1)

    def basis(d: torch.Tensor) -> torch.Tensor:      # 512×K: basis function j at each direction
        return torch.stack([eval_sh(eye[:, j].expand(512, k, 1), d, degree)[:, 0] for j in range(k)], 1)

    M = torch.linalg.lstsq(basis(dirs), basis(dirs @ R.to(torch.float64))).solution   # B(d) M = B(Rᵀd)
    return torch.einsum("kj,njc->nkc", M.to(sh.dtype), sh)


@dataclass
class Gaussians:
    """A set of N anisotropic 3D Gaussians (tensors on one device)."""

    means: torch.Tensor          # N×3
    log_scales: torch.Tensor     # N×3
    quats: torch.Tensor          # N×4 (w, x, y, z)
    opacity_logits: torch.Tensor  # N
    sh: torch.Tensor             # N×K×3, K = (degree + 1)²
    ids: torch.Tensor            # N int64, stable across edits

    # -- basic properties -----------------------------------------------------------
    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def sh_degree(self) -> int:
        return int(round(math.sqrt(self.sh.shape[1]))) - 1

    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    def rotations(self) -> torch.Tensor:
        return quat_to_rotmat(self.quats)

    def covariances(self) -> torch.Tensor:
        """N×3×3 world-space covariances R S Sᵀ Rᵀ."""
        M = self.rotations() * self.scales[:, None, :]
        return M @ M.transpose(1, 2)

    def colors(self, camera_center: torch.Tensor, degree: int | None = None) -> torch.Tensor:
        """View-dependent RGB (N×3, ≥ 0) seen from `camera_center`."""
        degree = self.sh_degree if degree is None else min(degree, self.sh_degree)
        dirs = self.means - camera_center.to(self.means)
        dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return (eval_sh(self.sh, dirs, degree) + 0.5).clamp_min(0.0)

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_points(cls, points, colors=None, sh_degree: int = 3, init_opacity: float = 0.1,
                    scale_factor: float = 1.0) -> "Gaussians":
        """Initialise isotropic Gaussians at `points` (scale = mean distance to 3 neighbours)."""
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float32)
        n = pts.shape[0]
        if n == 0:
            raise InputError("cannot initialise Gaussians from an empty point set")
        if colors is None:
            rgb = torch.full((n, 3), 0.5)
        else:
            rgb = torch.as_tensor(np.asarray(colors), dtype=torch.float32)
            if rgb.max() > 1.0:
                rgb = rgb / 255.0
        dist = knn_mean_distance(pts, k=3).clamp_min(1e-7) * scale_factor
        sh = torch.zeros(n, num_sh_bases(sh_degree), 3)
        sh[:, 0] = rgb_to_sh(rgb)
        return cls(
            means=pts.clone(),
            log_scales=torch.log(dist)[:, None].repeat(1, 3),
            quats=torch.tensor([1.0, 0, 0, 0]).repeat(n, 1),
            opacity_logits=torch.logit(torch.full((n,), init_opacity)),
            sh=sh,
            ids=torch.arange(n, dtype=torch.int64),
        )

    def _map(self, fn) -> "Gaussians":
        return Gaussians(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def to(self, device) -> "Gaussians":
        return self._map(lambda x: x.to(device))

    def detach(self) -> "Gaussians":
        return self._map(lambda x: x.detach().clone())

    def select(self, index: torch.Tensor) -> "Gaussians":
        """Subset by boolean mask or integer index (ids kept)."""
        return self._map(lambda x: x[index])

    def with_degree(self, degree: int) -> "Gaussians":
        """Pad or truncate SH coefficients to `degree`."""
        k = num_sh_bases(degree)
        if k <= self.sh.shape[1]:
            return replace(self, sh=self.sh[:, :k])
        pad = torch.zeros(len(self), k - self.sh.shape[1], 3, dtype=self.sh.dtype, device=self.device)
        return replace(self, sh=torch.cat([self.sh, pad], 1))

    def transformed(self, rotation, translation) -> "Gaussians":
        """The same Gaussians moved rigidly, x → R x + t: means, orientations and the view-dependent
        colour turn with them (SH bands rotated by a least-squares fit on sampled directions), so
        each Gaussian looks from every side as it did before the move; ids are kept."""
        R = torch.as_tensor(np.asarray(rotation), dtype=self.means.dtype, device=self.device)
        t = torch.as_tensor(np.asarray(translation), dtype=self.means.dtype, device=self.device)
        qr = torch.as_tensor(rotmat_to_quat(np.asarray(rotation, np.float64)), dtype=self.quats.dtype,
                             device=self.device)
        return replace(self, means=self.means @ R.T + t, quats=_quat_multiply(qr.expand_as(self.quats), self.quats),
                       sh=_rotate_sh(self.sh, R, self.sh_degree))

    @staticmethod
    def concat(parts: list["Gaussians"]) -> "Gaussians":
        degree = max(p.sh_degree for p in parts)
        parts = [p.with_degree(degree) for p in parts]
        return Gaussians(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(Gaussians)})

    def next_id(self) -> int:
        return int(self.ids.max()) + 1 if len(self) else 0

    # -- PLY (INRIA layout) ---------------------------------------------------------
    def save_ply(self, path: str | Path) -> None:
        from plyfile import PlyData, PlyElement

        g = self.detach().to("cpu")
        n, k = len(g), g.sh.shape[1]
        f_dc = g.sh[:, 0].numpy()
        f_rest = g.sh[:, 1:].transpose(1, 2).reshape(n, -1).numpy()  # channel-major, as INRIA
        names = (["x", "y", "z", "nx", "ny", "nz"] + [f"f_dc_{i}" for i in range(3)]
                 + [f"f_rest_{i}" for i in range(3 * (k - 1))] + ["opacity"]
                 + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])
        dtype = [(name, "f4") for name in names] + [("gaussian_id", "f8")]
        arr = np.empty(n, dtype=dtype)
        cols = np.concatenate([g.means.numpy(), np.zeros((n, 3), np.float32), f_dc, f_rest,
                               g.opacity_logits.numpy()[:, None], g.log_scales.numpy(), g.quats.numpy()], 1)
        for i, name in enumerate(names):
            arr[name] = cols[:, i]
        arr["gaussian_id"] = g.ids.numpy().astype(np.float64)  # exact below 2**53
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))

    @classmethod
    def load_ply(cls, path: str | Path) -> "Gaussians":
        from plyfile import PlyData

        path = Path(path)
        if not path.is_file():
            raise InputError(f"PLY file not found: {path}")
        try:
            v = PlyData.read(str(path))["vertex"]
        except Exception as exc:
            raise InputError(f"cannot read PLY {path}: {exc}") from exc
        props = [p.name for p in v.properties]
        needed = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"] + \
                 [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
        missing = [p for p in needed if p not in props]
        if missing:
            raise InputError(f"{path} is not a 3DGS PLY (missing {', '.join(missing)})")
        col = lambda name: np.asarray(v[name], dtype=np.float32)  # noqa: E731
        n = len(v["x"])
        rest_names = sorted((p for p in props if p.startswith("f_rest_")), key=lambda s: int(s.split("_")[-1]))
        if len(rest_names) % 3:
            raise InputError(f"{path}: f_rest count {len(rest_names)} is not a multiple of 3")
        k = len(rest_names) // 3 + 1
        if num_sh_bases(int(round(math.sqrt(k))) - 1) != k:
            raise InputError(f"{path}: {len(rest_names)} f_rest properties match no SH degree")
        sh = np.zeros((n, k, 3), np.float32)
        sh[:, 0] = np.stack([col(f"f_dc_{i}") for i in range(3)], 1)
        if k > 1:
            rest = np.stack([col(p) for p in rest_names], 1).reshape(n, 3, k - 1)
            sh[:, 1:] = rest.transpose(0, 2, 1)
        ids = (np.asarray(v["gaussian_id"], dtype=np.float64).astype(np.int64)
               if "gaussian_id" in props else np.arange(n, dtype=np.int64))
        t = torch.from_numpy
        return cls(
            means=t(np.stack([col("x"), col("y"), col("z")], 1)),
            log_scales=t(np.stack([col(f"scale_{i}") for i in range(3)], 1)),
            quats=t(np.stack([col(f"rot_{i}") for i in range(4)], 1)),
            opacity_logits=t(col("opacity")),
            sh=t(sh),
            ids=t(ids),
        )


def knn_mean_distance(points: torch.Tensor, k: int = 3) -> torch.Tensor:
    """Mean distance of every point to its k nearest neighbours (scipy KD-tree)."""
    from scipy.spatial import cKDTree

    pts = points.detach().cpu().numpy().astype(np.float64)
    if len(pts) < 2:
        return torch.ones(len(pts))
    kk = min(k + 1, len(pts))
    d, _ = cKDTree(pts).query(pts, k=kk)
    return torch.as_tensor(d[:, 1:].mean(1), dtype=torch.float32)


def typical_spacing(points: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Median distance of a point to its 4th-nearest neighbour (over at most `sample` points,
    drawn with `seed`): the set's typical spacing. Needs at least 5 points."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    queries = pts if len(pts) <= sample else pts[np.random.default_rng(seed).choice(len(pts), sample, replace=False)]
    d, _ = cKDTree(pts).query(queries, k=5)
    return float(np.median(d[:, 4]))


def single_linkage(points: np.ndarray, eps: float) -> np.ndarray:
    """Connected components of points linked within `eps` (single linkage): a label per point,
    0 … n_components − 1."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(pts).query_pairs(eps, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def morton_order(means: torch.Tensor | np.ndarray, bits: int = 21) -> np.ndarray:
    """Permutation sorting points along a 3D Morton (Z-order) curve."""
    m = np.asarray(means.detach().cpu() if isinstance(means, torch.Tensor) else means, np.float64)
    if len(m) == 0:
        return np.zeros(0, np.int64)
    lo, hi = m.min(0), m.max(0)
    q = ((m - lo) / np.maximum(hi - lo, 1e-12) * (2 ** bits - 1)).astype(np.uint64)
    code = np.zeros(len(m), np.uint64)
    for b in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b + axis)
    return np.argsort(code, kind="stable")
