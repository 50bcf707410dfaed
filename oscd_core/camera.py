"""Pinhole cameras, projection and COLMAP model reading (METHOD.md §1).

A `Camera` holds intrinsics (fx, fy, cx, cy, width, height) and the world-to-camera
pose (R, t) in the COLMAP/OpenCV convention: x_cam = R @ x_world + t, +z forward,
+y down. COLMAP models (binary or text) are read through pycolmap; models with lens
distortion are undistorted to PINHOLE with pycolmap before use.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import InputError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with a world-to-camera pose. Arrays are float64."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.float64).reshape(3))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- intrinsics -------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, R=None, t=None) -> "Camera":
        K = np.asarray(K, dtype=np.float64)
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height,
                   np.eye(3) if R is None else R, np.zeros(3) if t is None else t)

    # -- pose ---------------------------------------------------------------------------
    @property
    def world_to_camera(self) -> np.ndarray:
        """4×4 world-to-camera matrix."""
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.t
        return M

    @property
    def camera_to_world(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.R.T
        M[:3, 3] = self.center
        return M

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates: -Rᵀ t."""
        return -self.R.T @ self.t

    def with_pose(self, R: np.ndarray, t: np.ndarray) -> "Camera":
        return replace(self, R=R, t=t)

    @classmethod
    def look_at(cls, eye, target, up, fx, fy, cx, cy, width, height) -> "Camera":
        """Camera at `eye` looking at `target`; `up` is the world up direction (image -y)."""
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, up)
        if np.linalg.norm(x) < 1e-9:
            raise ValueError("look_at: view direction is parallel to up")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        return cls(fx, fy, cx, cy, width, height, R, -R @ eye)

    # -- geometry -----------------------------------------------------------------------
    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        return np.asarray(points_world, dtype=np.float64) @ self.R.T + self.t

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project N×3 world points; returns (N×2 pixel coordinates, N depths).

        Pixel centres are at integer + 0.5 (COLMAP convention: the top-left pixel
        covers [0, 1)²)."""
        pc = self.to_camera(points_world)
        z = pc[:, 2]
        safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
        uv = np.stack([self.fx * pc[:, 0] / safe + self.cx, self.fy * pc[:, 1] / safe + self.cy], 1)
        return uv, z

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera at another image size (intrinsics scaled per axis)."""
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy,
                       width=width, height=height)

    def scaled(self, factor: float) -> "Camera":
        return self.resized(max(1, round(self.width * factor)), max(1, round(self.height * factor)))

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height,
                "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(d["fx"], d["fy"], d["cx"], d["cy"], d["width"], d["height"], d["R"], d["t"])


@dataclass(frozen=True)
class Frame:
    """An image (H×W×3 float32 in [0, 1]) with its camera and name."""

    image: np.ndarray
    camera: Camera
    name: str


# ---------------------------------------------------------------------------------------
# COLMAP models
# ---------------------------------------------------------------------------------------
_PINHOLE_MODELS = {"SIMPLE_PINHOLE", "PINHOLE"}


@dataclass
class ColmapModel:
    """Cameras (by image name) and sparse points of a COLMAP reconstruction."""

    cameras: dict[str, Camera]
    points: np.ndarray          # P×3 float64
    colors: np.ndarray          # P×3 uint8
    distorted: bool = False     # True when some camera model has distortion parameters
    path: Path | None = None

    @property
    def names(self) -> list[str]:
        return sorted(self.cameras)


def _intrinsics(cam) -> tuple[float, float, float, float]:
    return (float(cam.focal_length_x), float(cam.focal_length_y),
            float(cam.principal_point_x), float(cam.principal_point_y))


def read_colmap_model(path: str | Path) -> ColmapModel:
    """Read a COLMAP model folder (cameras/images/points3D as .bin or .txt)."""
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise InputError(f"COLMAP model folder not found: {path}")
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises generic errors on bad files
        raise InputError(f"cannot read COLMAP model in {path}: {exc}") from exc
    cameras: dict[str, Camera] = {}
    distorted = False
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        distorted |= cam.model_name not in _PINHOLE_MODELS
        pose = image.cam_from_world()
        R = np.asarray(pose.rotation.matrix(), dtype=np.float64)
        t = np.asarray(pose.translation, dtype=np.float64)
        fx, fy, cx, cy = _intrinsics(cam)
        cameras[image.name] = Camera(fx, fy, cx, cy, cam.width, cam.height, R, t)
    if not cameras:
        raise InputError(f"COLMAP model in {path} has no registered images")
    pts = [(p.xyz, p.color) for p in rec.points3D.values()]
    points = np.array([p[0] for p in pts], dtype=np.float64).reshape(-1, 3)
    colors = np.array([p[1] for p in pts], dtype=np.uint8).reshape(-1, 3)
    return ColmapModel(cameras, points, colors, distorted, path)


def undistort_colmap_model(model_dir: str | Path, image_dir: str | Path, out_dir: str | Path) -> tuple[ColmapModel, Path]:
    """Undistort a COLMAP model and its images to PINHOLE with pycolmap.

    Returns the undistorted model and the folder of undistorted images."""
    import pycolmap

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pycolmap.undistort_images(str(out_dir), str(model_dir), str(image_dir))
    model = read_colmap_model(out_dir / "sparse")
    return model, out_dir / "images"


def write_colmap_text(path: str | Path, cameras: dict[str, Camera], points: np.ndarray | None = None,
                      colors: np.ndarray | None = None) -> None:
    """Write cameras (one PINHOLE camera per image) and points as a COLMAP text model."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    names = sorted(cameras)
    with open(path / "cameras.txt", "w") as f:
        f.write("# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        for i, n in enumerate(names, 1):
            c = cameras[n]
            f.write(f"{i} PINHOLE {c.width} {c.height} " + _nums(c.fx, c.fy, c.cx, c.cy) + "\n")
    with open(path / "images.txt", "w") as f:
        f.write("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for i, n in enumerate(names, 1):
            c = cameras[n]
            q = rotmat_to_quat(c.R)
            f.write(f"{i} " + _nums(*q, *c.t) + f" {i} {n}\n\n")
    with open(path / "points3D.txt", "w") as f:
        f.write("# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[]\n")
        if points is not None:
            cols = np.full((len(points), 3), 128, np.uint8) if colors is None else colors
            for i, (p, c) in enumerate(zip(points, cols), 1):
                f.write(f"{i} " + _nums(*p) + f" {int(c[0])} {int(c[1])} {int(c[2])} 0\n")


def _nums(*values) -> str:
    """Numbers as shortest round-trip decimal text (numpy 2 scalars repr as np.float64(...))."""
    return " ".join(repr(float(v)) for v in values)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion (w, x, y, z) with w ≥ 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) → rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray | None = None) -> float:
    """The angle (degrees) of the rotation Ra·Rbᵀ (Rb None: of Ra itself)."""
    R = np.asarray(Ra, np.float64) if Rb is None else np.asarray(Ra, np.float64) @ np.asarray(Rb, np.float64).T
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(centroid, unit normal, rms distance) of the least-squares plane of N×3 points."""
    c = points.mean(0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    return c, vt[2], float(s[2] / np.sqrt(len(points)))


def floor_plane(cameras: Sequence[Camera], points: np.ndarray | None = None, spacing: float = 0.0,
                tries: int = 300) -> tuple[np.ndarray, float | None]:
    """The scene's up direction (unit) and its floor: the dominant plane of `points` (RANSAC, inliers
    within `spacing`, normals within 35° of the cameras' up) as (normal, offset) with normal·x =
    offset on it; without such a plane, the mean of the cameras' up axes (OpenCV cameras: −y) and
    None. Cameras that look down a little tilt their mean up axis by as much; a floor does not."""
    up = np.mean([-np.asarray(c.R, np.float64)[1] for c in cameras], 0)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-9 else np.array([0.0, 0.0, 1.0])
    if points is None or len(points) < 50 or spacing <= 0:
        return up, None
    rng = np.random.default_rng(0)
    pts = np.asarray(points, np.float64)
    pts = pts[rng.choice(len(pts), min(len(pts), 20000), replace=False)]
    best, best_n = None, 0
    for _ in range(tries):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n = n / np.linalg.norm(n)
        n = n if n @ up >= 0 else -n
        if n @ up < np.cos(np.radians(35)):
            continue
        inl = np.abs((pts - a) @ n) <= spacing
        if inl.sum() > best_n:
            best, best_n = inl, int(inl.sum())
    if best is None or best_n < 0.05 * len(pts):
        return up, None
    centre, n, _ = fit_plane(pts[best])
    n = n if n @ up >= 0 else -n
    return n, float(n @ centre)


def similarity_align(src: np.ndarray, dst: np.ndarray, scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: scale s, rotation R, translation t minimising |s R src + t − dst|² (scale=False: s = 1,
    the rigid fit)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(xd.T @ xs / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def scene_extent(cameras) -> float:
    """3DGS's 'cameras extent': 1.1 × the largest camera-centre distance from their mean."""
    c = np.stack([cam.center for cam in cameras])
    return float(1.1 * max(np.linalg.norm(c - c.mean(0), axis=1).max(), 1e-3))
