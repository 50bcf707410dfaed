"""Geometry of changes injected into a real capture (issue 12): surface frames on the real
scene, the generator's solids ray-cast for a real camera with occlusion by the real depth,
and 3D surface patches projected per view.

An injected object lives in a `SurfaceFrame`: a similarity from the object's local frame
(metres, +z = the real surface normal, z = 0 on the surface; the synthetic generator's own
convention) to the world of the COLMAP model. A real camera seen from that frame is
another pinhole camera, so `raycast.render_view` renders the object unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..camera import Camera
from .raycast import DeviceTextures, render_view
from .scene import Light, Material, Part, Region, SceneObject, SiteState

PLANE_ID = 2 ** 30          # id of the helper plane that receives an object's contact shadow


@dataclass(frozen=True)
class SurfaceFrame:
    """x_world = origin + scale · R @ x_local (R's columns: local x, y, z axes in the world)."""

    origin: np.ndarray
    R: np.ndarray
    scale: float

    def to_local(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, np.float64) - self.origin) @ self.R / self.scale

    def to_world(self, x: np.ndarray) -> np.ndarray:
        return self.origin + self.scale * np.asarray(x, np.float64) @ self.R.T

    def camera(self, cam: Camera) -> Camera:
        """The real camera expressed in the local frame (z-depths are divided by `scale`)."""
        return replace(cam, R=cam.R @ self.R, t=(cam.R @ self.origin + cam.t) / self.scale)

    def to_dict(self) -> dict:
        return {"origin": [round(float(v), 6) for v in self.origin],
                "axes": [[round(float(v), 6) for v in row] for row in self.R.T],
                "scale": round(float(self.scale), 6)}


def frame_from_normal(origin: np.ndarray, normal: np.ndarray, up: np.ndarray, scale: float) -> SurfaceFrame:
    """A frame with local +z along `normal` and local +x horizontal (⊥ world `up`) when possible."""
    z = normal / np.linalg.norm(normal)
    x = np.cross(up, z)
    if np.linalg.norm(x) < 0.2:            # a floor: any horizontal x will do
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return SurfaceFrame(np.asarray(origin, np.float64), np.stack([x, y, z], 1), float(scale))


def backproject_map(cam: Camera, depth: np.ndarray) -> np.ndarray:
    """World point (H×W×3) of every pixel centre at its z-depth."""
    H, W = depth.shape
    u = (np.arange(W) + 0.5 - cam.cx) / cam.fx
    v = (np.arange(H) + 0.5 - cam.cy) / cam.fy
    xc = np.stack([u[None, :].repeat(H, 0) * depth, v[:, None].repeat(W, 1) * depth, depth], -1)
    return (xc.reshape(-1, 3) - cam.t) @ cam.R


def local_support(cam: Camera, world: np.ndarray, depth: np.ndarray, row: int, col: int, radius: float
                  ) -> np.ndarray:
    """Real surface points of view `cam` within 3D distance `radius` of pixel (row, col)."""
    H, W = depth.shape
    z = float(depth[row, col])
    rpx = int(np.ceil(radius * cam.fx / max(z, 1e-9))) + 1
    r0, r1, c0, c1 = max(row - rpx, 0), min(row + rpx + 1, H), max(col - rpx, 0), min(col + rpx + 1, W)
    P = world.reshape(H, W, 3)[r0:r1, c0:c1].reshape(-1, 3)
    p = world.reshape(H, W, 3)[row, col]
    return P[np.linalg.norm(P - p, axis=1) <= radius]


def object_state(obj: SceneObject, light_local: np.ndarray, plane_radius: float, flat_tex: int) -> SiteState:
    """A site holding one object at the local origin and a thin plane (z ≤ 0) that only
    receives its shadow; sun light from `light_local`."""
    L = tuple(float(v) for v in light_local / np.linalg.norm(light_local))
    plane = SceneObject(PLANE_ID, "contact_plane", "plane", (0.0, 0.0, -0.002), 0.0,
                        (Part("box", (0, 0, 0), (plane_radius, plane_radius, 0.002), Material(flat_tex, 1.0)),),
                        static=True, casts_shadow=False)
    return SiteState((obj, plane), Light("sun", L), False, Region("disc", (0.0, 0.0, plane_radius)), (0.0, 0.0, 0.0))


@dataclass
class ObjectView:
    """An injected object in one real view: coverage α of its visible part (H×W, 0–1), its
    linear radiance where covered (H×W×3, unshaded by the real scene), the exact GT mask
    (visible pixel centres), the pixels its plane is shadowed on the real surface (0–1) and
    its world z-depth at pixel centres (0 = not hit)."""

    alpha: np.ndarray
    radiance: np.ndarray
    mask: np.ndarray
    shadow: np.ndarray
    depth: np.ndarray

    @property
    def pixels(self) -> int:
        return int(self.mask.sum())


def occlusion_depth(depth: np.ndarray) -> np.ndarray:
    """The real depth used to occlude injected objects: a 5×5 median removes isolated 3DGS
    floaters, which would otherwise punch holes into an object."""
    return cv2.medianBlur(depth.astype(np.float32), 5)


def render_object(frame: SurfaceFrame, state: SiteState, object_id: int, cam: Camera, real_depth: np.ndarray,
                  tex: DeviceTextures, occlusion_tol: float, ss: int = 2) -> ObjectView:
    """Ray-cast the object of `state` for the real camera `cam` at ss× resolution, hide what
    the real scene (z-depth `real_depth`, scene units) has in front of it (relative
    tolerance `occlusion_tol`), and reduce to coverage, radiance and mask; the contact
    shadow comes from one more pass at 1× with the helper plane."""
    H, W = cam.height, cam.width
    occ = occlusion_depth(real_depth)
    alone = replace(state, objects=tuple(o for o in state.objects if o.id != PLANE_ID))
    lin, ids, dep = render_view(alone, frame.camera(cam).resized(W * ss, H * ss), tex, ss=1)
    occ_up = np.repeat(np.repeat(occ, ss, 0), ss, 1)
    vis = (ids == object_id) & (dep * frame.scale <= occ_up * (1.0 + occlusion_tol))
    blocks = vis.reshape(H, ss, W, ss)
    a = blocks.mean((1, 3))
    col = (lin * vis[..., None]).reshape(H, ss, W, ss, 3).sum((1, 3)) / np.maximum(blocks.sum((1, 3)), 1)[..., None]
    # the GT mask is α ≥ ½: the pixel is mostly covered by the visible object
    mask = a >= 0.5
    z_obj = np.where(ids == object_id, dep * frame.scale, 0.0).reshape(H, ss, W, ss).max((1, 3))
    # contact shadow: the plane's shading relative to its unshadowed value, where the plane is
    # not hidden by the real scene
    shadow = np.zeros((H, W), np.float32)
    if any(o.id == PLANE_ID for o in state.objects):
        lin1, ids1, dep1 = render_view(state, frame.camera(cam), tex, ss=1)
        plane = (ids1 == PLANE_ID) & (dep1 * frame.scale <= occ * (1.0 + occlusion_tol))
        if plane.any():
            lz = float(state.light.vector[2])
            lit = state.light.ambient[1] + state.light.color[1] * max(lz, 0.0)
            f = np.clip(lin1[..., 1] / max(lit * _flat_albedo(tex, state), 1e-6), 0, 1)
            full = 1.0 - state.light.ambient[1] / lit
            shadow = np.where(plane, np.clip((1.0 - f) / max(full, 1e-6), 0, 1), 0.0).astype(np.float32)
    return ObjectView(a.astype(np.float32), col.astype(np.float32), mask, shadow, z_obj.astype(np.float32))


def _flat_albedo(tex: DeviceTextures, state: SiteState) -> float:
    m = next(o for o in state.objects if o.id == PLANE_ID).parts[0].material
    return tex.means[m.tex] * m.tint[1]


def visible_pixels(frame: SurfaceFrame, state: SiteState, object_id: int, cam: Camera, real_depth: np.ndarray,
                   occlusion_tol: float, scale: float) -> int:
    """Full-resolution pixels of the object visible in `cam`, from a render at `scale`."""
    from .raycast import id_depth

    small = frame.camera(cam).scaled(scale)
    ids, dep = id_depth(state, small)
    occ = cv2.resize(occlusion_depth(real_depth), (small.width, small.height), interpolation=cv2.INTER_NEAREST)
    vis = (ids == object_id) & (dep * frame.scale <= occ * (1.0 + occlusion_tol))
    return int(round(vis.sum() * (cam.width * cam.height) / (small.width * small.height)))


def patch_mask(frame: SurfaceFrame, half: tuple[float, float], cam: Camera, depth: np.ndarray, thickness: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels whose real surface point lies on the rectangular patch |x| ≤ a, |y| ≤ b,
    |z| ≤ thickness of the frame (local units), and their local (x, y) coordinates."""
    H, W = depth.shape
    loc = frame.to_local(backproject_map(cam, depth)).reshape(H, W, 3)
    inside = (np.abs(loc[..., 0]) <= half[0]) & (np.abs(loc[..., 1]) <= half[1]) & (np.abs(loc[..., 2]) <= thickness)
    return inside & (depth > 0), loc[..., :2]


def penetration(frame: SurfaceFrame, obj: SceneObject, support: np.ndarray) -> float:
    """Share of nearby real surface points that lie inside the object's box (shrunk by 15 %,
    above a quarter of its height): real geometry the object would cut through."""
    if len(support) == 0:
        return 0.0
    lo, hi = (np.asarray(v) for v in obj.aabb())
    c, h = (lo + hi) / 2, (hi - lo) / 2 * 0.85
    loc = frame.to_local(support)
    inside = np.all(np.abs(loc - c) <= h, axis=1) & (loc[:, 2] > 0.25 * (hi[2] - lo[2]) + lo[2])
    return float(inside.mean())
