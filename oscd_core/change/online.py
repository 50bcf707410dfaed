"""Online scene change detection: the per-frame loop of METHOD.md §2–§4, refinement
and the offline mode.

For every incoming frame (RGB + intrinsics, pose unknown): localise against the pose
index → one forward pass of R_ref at the estimated pose giving both the render and
the sparse blending weights → change cues → n_iter Adam steps of L_SSF (sparse path)
→ the mask m > 0.5. `OnlineDetector.process` does one frame; `detect_online` streams
any iterable of frames (a folder, a folder being filled, a generator) and yields one
`FrameResult` per frame as soon as it is computed, pipelined by default (`pipeline`: the
stages that need only R_ref, `prepare`, run for the next frames in whichever thread is free
while `commit`, fusion + mask, runs frame by frame in the calling thread; the same
results). Unreadable and unlocalised frames are reported in their result, never raised.
`refine` adds a fixed number of uniform steps over all frames; `detect_offline` optimises
all frames jointly.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Collection, Iterable, Iterator, Literal, Protocol

import numpy as np
import torch

from ..camera import Camera, Frame
from ..gaussians import Gaussians
from ..io import fit_max_side, is_image, read_image
from ..pose import Localiser, PoseResult
from ..recon.reference import ReferenceScene
from ..render import BlendWeights, blend_weights
from .config import ChangeConfig, resolve_config
from .cues import ChangeCues, compute_cues, get_dense_features
from .fusion import fuse_frame, optimise
from .pipeline import pipelined, with_intra_op_threads
from .representation import ChangeState, ChangeView
from .segments import pixel_segments, segments_for
from .snap import edge_guide

log = logging.getLogger(__name__)

MODULES = ("descriptors", "retrieval", "pose", "render", "cues", "fusion", "mask")


@dataclass
class FrameResult:
    """The outcome of one frame. `camera` has the estimated pose when status is 'ok';
    `mask` is H×W bool (None when the frame got no mask); `cues` only on request.
    timings_ms: descriptors/retrieval/pose (localisation), render (one forward pass of
    R_ref: RGB + the sparse W_view), cues, fusion (the n_iter Adam steps), mask."""

    name: str
    status: Literal["ok", "unlocalised", "unreadable"]
    camera: Camera | None = None
    mask: np.ndarray | None = None
    cues: dict[str, np.ndarray] | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    reason: str = ""
    inliers: int = 0

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict:
        return {"name": self.name, "status": self.status, "reason": self.reason, "inliers": self.inliers,
                "camera": None if self.camera is None else self.camera.to_dict(),
                "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()}}


def _as_reference(reference) -> ReferenceScene:
    if isinstance(reference, ReferenceScene):
        return reference
    if isinstance(reference, Gaussians):
        return ReferenceScene(reference)
    raise TypeError(f"reference must be a ReferenceScene or Gaussians, not {type(reference).__name__}")


def _fit_size(image: np.ndarray, camera: Camera, max_side: int) -> tuple[np.ndarray, Camera]:
    """Downscale the frame (and its camera) so its longer side is at most max_side;
    rescale the camera when it was calibrated at another size."""
    h, w = image.shape[:2]
    if (camera.width, camera.height) != (w, h):
        camera = camera.resized(w, h)
    return fit_max_side(image, camera, max_side)


@dataclass
class PreparedFrame:
    """A frame after the stages that need only R_ref (`OnlineDetector.prepare`): its image
    fitted to `max_side`, camera, the render of R_ref, its view (cue + W_view) and cues, and
    the timings so far; `result` instead when the frame ends there (unreadable, unlocalised)."""

    name: str
    timings_ms: dict[str, float]
    image: np.ndarray | None = None
    camera: Camera | None = None
    inliers: int = 0
    dense: torch.Tensor | None = None
    rendered: np.ndarray | None = None
    view: ChangeView | None = None
    cues: ChangeCues | None = None
    result: FrameResult | None = None


class FrameLocaliser(Protocol):
    """A localiser plug-in: the pose of one frame from its image and intrinsics. Its result
    has `ok`, `camera` (with the pose), `reason`, `inliers` and `timings_ms` (the
    `descriptors`, `retrieval`, `pose` modules), as `oscd_core.pose.PoseResult`. In the
    pipelined loop with workers (`loop.workers` ≥ 1) it may localise two frames at once, in
    two threads, the later one first: a plug-in that keeps state from frame to frame (a
    tracker) needs `loop.workers=0` (every stage in the calling thread, in frame order) or
    `loop.sequential`."""

    def localise(self, image: np.ndarray, camera: Camera) -> PoseResult: ...


class OnlineDetector:
    """Online change detection over one inspection round (stateful, one frame at a time).

    Memory: the state keeps, per localised frame, what refinement needs (its cue and its
    sparse blending weights). `keep_views=True` also keeps each frame's image, the render of
    R_ref at its pose and its cue maps in `.images`, `.renders`, `.cues` (the baselines
    need them): at 320×240 that is 2,764,800 bytes more per frame (image and render
    H×W×3 float32, the three H×W float32 cue maps)."""

    def __init__(self, reference, pose_index=None, config: ChangeConfig | str | None = None,
                 localiser: FrameLocaliser | None = None, keep_views: bool = False):
        self.config = resolve_config(config)
        self.keep_views = keep_views
        self.reference = _as_reference(reference)
        self.gaussians = self.reference.gaussians.detach().to("cpu")
        self.state = ChangeState.create(self.gaussians, self.config.fusion)
        # the floor of the object segments needs the survey's cameras: the reference's, or the pose index's
        survey = list(self.reference.cameras.values()) or \
            (list(pose_index.cameras().values()) if hasattr(pose_index, "cameras") else [])
        self.state.segments = segments_for(self.gaussians, survey, self.config.fusion)
        self.pose_index = pose_index
        self._localiser = localiser
        self.features = get_dense_features(self.config.cues)
        self.results: list[FrameResult] = []
        self.cues: dict[str, ChangeCues] = {}     # kept when keep_views (baselines need them)
        self.images: dict[str, np.ndarray] = {}   # kept when keep_views
        self.renders: dict[str, np.ndarray] = {}  # R_ref at each frame's pose, kept when keep_views
        self._sh_degree = self.gaussians.sh_degree
        self._use_numba = self.config.render_backend == "numba"
        with torch.no_grad():     # R_ref is frozen during the round: its covariances once, not per frame
            self._cov3d = self.gaussians.covariances() if self._use_numba else None
        # the localiser's XFeat pass gives the frame's dense map when the cue uses the same one
        c, p = self.config.cues, self.config.pose
        self._reuse_dense = (c.feature == "xfeat" and c.feature_upsample == 1.0 and c.feature_relight_sigma == 0
                             and c.feature_max_side == p.query_max_side and c.feature_weight != 0)

    @property
    def localiser(self):
        if self._localiser is None:
            if self.pose_index is None:
                raise ValueError("OnlineDetector: no pose index given; pass pose_index or known poses")
            self._localiser = Localiser(self.pose_index, self.config.pose)
        return self._localiser

    # -- one frame -----------------------------------------------------------------------
    def render_reference(self, camera: Camera, min_weight: float = 0.0) -> tuple[np.ndarray, ChangeView]:
        """R_ref at `camera` in one forward pass: the RGB render (H×W×3, black background)
        and the fusion record of the view (W_view and Wᵀ_view as CSR, weights below
        `min_weight` dropped; no cue yet)."""
        center = torch.as_tensor(camera.center, dtype=self.gaussians.means.dtype)
        colors = self.gaussians.colors(center, self._sh_degree)
        if self._use_numba:
            from ..render.numba_backend import render_with_weights

            t_stop = min_weight if self.config.fusion.render_stop else 0.0
            rgb, csr = render_with_weights(self.gaussians, camera, colors, min_weight, t_stop=t_stop, cov3d=self._cov3d)
            return rgb.clamp(0, 1).numpy(), ChangeView.from_csr("", camera, torch.zeros(0), csr)
        bw = blend_weights(self.gaussians, camera, min_weight=0.0, backend="torch")
        rgb = bw.render(colors).clamp(0, 1).numpy()
        if min_weight > 0:
            keep = bw.weight >= min_weight
            bw = BlendWeights(bw.pixel[keep], bw.gaussian[keep], bw.weight[keep], bw.height, bw.width, bw.n_gaussians)
        return rgb, ChangeView.from_weights("", camera, torch.zeros(0), bw)

    def warm_up(self, camera: Camera) -> None:
        """Compile or load the kernels and models once, outside any timed loop: the localiser
        (when a pose index is given), one render of R_ref at `camera` and the cues of that
        render against itself."""
        if self.pose_index is not None:
            self.localiser  # noqa: B018 - builds the localiser (XFeat, the index's matchers)
        rendered, _ = self.render_reference(camera, self.config.fusion.min_weight)
        compute_cues(rendered, rendered, self.config.cues, self.features)

    def localise_frame(self, frame: Frame, camera: Camera | None = None) -> PreparedFrame:
        """The first stage of a frame: its image checked and fitted to `max_side`, then its pose
        (`camera`: a known pose, which skips localisation). An unreadable or unlocalised frame
        ends here with its `FrameResult` in `.result`."""
        t = {k: 0.0 for k in MODULES}
        p = PreparedFrame(frame.name, t)
        if frame.image is None:
            p.result = FrameResult(frame.name, "unreadable", timings_ms=t,
                                   reason=getattr(frame, "reason", "") or "image could not be read")
            return p
        try:
            image = np.asarray(frame.image, dtype=np.float32)
            if image.ndim != 3 or image.shape[2] < 3:
                raise ValueError(f"expected an H×W×3 image, got shape {image.shape}")
            image = np.ascontiguousarray(image[..., :3])
            image, intr = _fit_size(image, frame.camera, self.config.max_side)
        except Exception as exc:
            p.result = FrameResult(frame.name, "unreadable", reason=str(exc), timings_ms=t)
            return p
        p.image = image
        if camera is not None:
            p.camera = camera if (camera.width, camera.height) == (intr.width, intr.height) else \
                camera.resized(intr.width, intr.height)
            return p
        reuse = self._reuse_dense and isinstance(self.localiser, Localiser)   # a plug-in may not offer it
        pr = self.localiser.localise(image, intr, with_dense=True) if reuse else self.localiser.localise(image, intr)
        t.update({k: float(v) for k, v in pr.timings_ms.items() if k in t})
        if not pr.ok:
            log.info("frame %s unlocalised: %s", frame.name, pr.reason)
            p.result = FrameResult(frame.name, "unlocalised", reason=pr.reason, timings_ms=t, inliers=pr.inliers)
            return p
        cam, p.inliers, p.dense = pr.camera, pr.inliers, getattr(pr, "dense", None)
        p.camera = cam if (cam.width, cam.height) == (intr.width, intr.height) else cam.resized(intr.width, intr.height)
        return p

    def render_frame(self, p: PreparedFrame) -> PreparedFrame:
        """The second stage: one forward pass of R_ref at the frame's pose, the render and the
        sparse blending weights (its view, no cue yet). Needs only R_ref, not the state."""
        if p.result is not None:
            return p
        t0 = time.perf_counter()
        p.rendered, p.view = self.render_reference(p.camera, self.config.fusion.min_weight)
        p.view.name = p.name
        p.view.matrices()
        p.timings_ms["render"] = (time.perf_counter() - t0) * 1e3
        return p

    def cue_frame(self, p: PreparedFrame) -> PreparedFrame:
        """The third stage: the change cues of the frame against its render (the view's C)."""
        if p.result is not None:
            return p
        t0 = time.perf_counter()
        c, f = self.config.cues, self.config.fusion
        region = None
        if c.feature_texture_gate > 0 and c.feature_gate_region == "unsegmented" and self.state.segments is not None:
            region = pixel_segments(p.view, self.state.segments, f.segment_min_weight, f.compiled) < 0
        p.cues = compute_cues(p.image, p.rendered, c, self.features, inference_features=p.dense, gate_region=region)
        p.view.cue = p.cues.combined.reshape(-1).float().contiguous()
        if self.config.fusion.snap_radius > 0:
            p.view.guide = edge_guide(p.image, p.rendered)
        p.dense = None
        p.timings_ms["cues"] = (time.perf_counter() - t0) * 1e3
        return p

    def prepare(self, frame: Frame, camera: Camera | None = None) -> PreparedFrame:
        """Everything of a frame that needs only R_ref (localisation, render, cues): it can run
        ahead of `commit` of the frames before it (the pipelined loop)."""
        return self.cue_frame(self.render_frame(self.localise_frame(frame, camera)))

    def commit(self, p: PreparedFrame, n_iter: int | None = None) -> FrameResult:
        """The stage that needs the round's state: the prepared view joins it, n_iter fusion
        steps, the mask. Frames must be committed in their order."""
        if p.result is not None:
            self.results.append(p.result)
            return p.result
        t0 = time.perf_counter()
        self.state.add_view(p.view)
        fuse_frame(self.state, self.config.fusion.n_iter if n_iter is None else n_iter)
        t1 = time.perf_counter()
        mask = self.state.online_mask(len(self.state.views) - 1)
        t2 = time.perf_counter()
        p.timings_ms.update(fusion=(t1 - t0) * 1e3, mask=(t2 - t1) * 1e3)
        if self.keep_views:
            self.cues[p.name] = p.cues
            self.images[p.name] = p.image
            self.renders[p.name] = p.rendered
        r = FrameResult(p.name, "ok", p.camera, mask, p.cues.numpy() if self.config.keep_cues else None,
                        p.timings_ms, inliers=p.inliers)
        self.results.append(r)
        return r

    def process(self, frame: Frame, camera: Camera | None = None, n_iter: int | None = None) -> FrameResult:
        """Detect changes in one frame (`prepare` then `commit`). `camera`: a known pose (skips
        localisation)."""
        return self.commit(self.prepare(frame, camera), n_iter)

    def stream(self, frames: Iterable[Frame], poses: dict[str, Camera] | None = None,
               sequential: bool | None = None) -> Iterator[FrameResult]:
        """`process` over `frames`, one result per frame in order: pipelined (`pipeline`: the
        next frames are read, localised, rendered and their cues computed by `loop.workers`
        worker threads and the calling thread, whichever is free, while this one is fused; the
        same results) unless `sequential` (default
        `config.loop.sequential`). Every stage runs with `loop.threads` intra-op threads (the
        calling thread too, while the stream runs)."""
        loop = self.config.loop
        seq = loop.sequential if sequential is None else sequential
        cam = (lambda f: None) if poses is None else (lambda f: poses.get(f.name))
        if seq:
            return with_intra_op_threads((self.process(f, cam(f)) for f in frames), loop.threads)
        stages = [lambda f: self.localise_frame(f, cam(f)), self.render_frame, self.cue_frame]
        return with_intra_op_threads(pipelined(frames, stages, self.commit, workers=loop.workers,
                                               in_flight=loop.in_flight, threads=loop.threads, name="oscd-online"),
                                     loop.threads)

    # -- after the round -----------------------------------------------------------------
    def masks(self) -> dict[str, np.ndarray]:
        """Current masks of every localised frame."""
        return self.state.masks()

    def refine(self, extra_steps: int | None = None) -> dict[str, np.ndarray]:
        """Post-refinement: a fixed number of extra steps uniformly over all frames
        (default `fusion.refinement_steps`: a budget per view), then the refined mask of every
        localised frame."""
        return refine(self.state, extra_steps)


def refine(state: ChangeState, steps: int | None = None, progress: str | None = "refining change masks"
           ) -> dict[str, np.ndarray]:
    """Post-refinement of a round's state (in place): `steps` more fusion steps over all its
    views (default `fusion.refinement_steps`), with one value per Gaussian unless
    `fusion.refine_lobe` (`ChangeState.drop_lobe`), then its refined masks by frame name
    (`ChangeState.refined_masks`)."""
    n = state.config.refinement_steps(len(state.views)) if steps is None else int(steps)
    if not state.config.refine_lobe:
        state.drop_lobe()
    optimise(state, n, progress=progress)
    return state.refined_masks()


def detect_online(reference, pose_index, frames: Iterable[Frame], config: ChangeConfig | str | None = None,
                  detector: OnlineDetector | None = None, poses: dict[str, Camera] | None = None,
                  progress: bool = True, sequential: bool | None = None) -> Iterator[FrameResult]:
    """Stream one `FrameResult` per frame of `frames` (any iterable, consumed lazily; read
    ahead by the pipelined loop, see `OnlineDetector.stream`).

    `poses`: known cameras by frame name (skips localisation; benchmarks of fusion
    alone). Pass `detector` to keep the state for `refine` afterwards. `sequential`: the
    one-frame-at-a-time loop instead of the pipelined one (default `config.loop.sequential`)."""
    det = detector or OnlineDetector(reference, pose_index, config)
    from tqdm.auto import tqdm

    bar = tqdm(desc="online change detection", unit="frame", disable=None if progress else True, leave=False)
    results = det.stream(frames, poses, sequential)
    try:
        for r in results:
            bar.update(1)
            bar.set_postfix_str(f"{r.name}: {r.status}")
            yield r
    finally:
        results.close()   # stops the pipeline's workers when the caller stops early
        bar.close()


def detect_offline(reference, pose_index, frames: Iterable[Frame], config: ChangeConfig | str | None = None,
                   steps: int | None = None, poses: dict[str, Camera] | None = None,
                   detector: OnlineDetector | None = None) -> tuple[list[FrameResult], dict[str, np.ndarray]]:
    """Offline mode: localise and compute cues of all frames first, then optimise all of
    them jointly (`fusion.offline_budget`, uniform sampling). Returns (per-frame results
    without masks, masks by frame name)."""
    det = detector or OnlineDetector(reference, pose_index, config)
    results = [det.process(f, None if poses is None else poses.get(f.name), n_iter=0) for f in frames]
    for r in results:
        r.mask = None
    n = det.config.fusion.offline_budget(len(det.state.views)) if steps is None else steps
    optimise(det.state, n, progress="offline fusion")
    return results, det.state.complete_masks(det.state.masks())


def replay_online(geometry: Gaussians, views: list[ChangeView], config: ChangeConfig | str | None = None,
                  n_iter: int | None = None, rule: str | None = None, segments: np.ndarray | None = None
                  ) -> tuple[dict[str, np.ndarray], float, ChangeState]:
    """Re-run only the online fusion on views already prepared (same poses and cues) with
    another n_iter (or another mask `rule`): masks, fusion seconds and the final state
    (benchmark sweeps and variants). `segments`: R_ref's object segments for
    `fusion.segment_fill` (e.g. the detector's `state.segments`; default: from `geometry`, no floor)."""
    cfg = resolve_config(config)
    st = ChangeState.create(geometry, cfg.fusion)
    st.segments = segments if segments is not None else segments_for(geometry, (), cfg.fusion)
    masks = {}
    t0 = time.perf_counter()
    for v in views:
        st.add_view(v)
        fuse_frame(st, n_iter)
        masks[v.name] = st.online_mask(len(st.views) - 1, rule)
    return masks, time.perf_counter() - t0, st


# ---------------------------------------------------------------------------------------
# frame sources
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class UnreadableFrame:
    """A frame whose image could not be read: `image` is None, `reason` says why."""

    name: str
    camera: Camera
    reason: str
    image: None = None


def frames_from_folder(path: str | Path, camera: Camera | dict[str, Camera], watch: bool = False,
                       stop_marker: str = "DONE", timeout: float | None = 60.0, poll_s: float = 0.2,
                       only: Collection[str] | None = None) -> Iterator[Frame | UnreadableFrame]:
    """Frames of the images in a folder, in name order, with intrinsics `camera` (one for
    all, or by image stem). With `watch`, keep waiting for new images (a folder being
    filled) until the file `stop_marker` appears in it, or no new image arrived for
    `timeout` seconds (None: forever). A file is read once its size is stable. Images
    that cannot be read come as `UnreadableFrame`. `only`: just the images with these
    stems (the others are not read)."""
    from ..errors import InputError

    folder = Path(path)
    if not folder.is_dir() and not watch:
        raise InputError(f"frame folder not found: {folder}")
    seen: set[str] = set()
    sizes: dict[str, int] = {}
    last_new = time.monotonic()

    def cam_for(stem: str) -> Camera:
        if isinstance(camera, dict):
            if stem not in camera:
                raise InputError(f"no intrinsics for frame {stem!r}")
            return camera[stem]
        return camera

    while True:
        ready = []
        if folder.is_dir():
            for p in sorted(folder.iterdir()):
                if p.name in seen or not is_image(p) or (only is not None and p.stem not in only):
                    continue
                if watch:
                    size = p.stat().st_size
                    if sizes.get(p.name) != size or size == 0:
                        sizes[p.name] = size       # not stable yet: look again next poll
                        continue
                ready.append(p)
        for p in ready:
            seen.add(p.name)
            last_new = time.monotonic()
            try:
                cam = cam_for(p.stem)
            except InputError as exc:
                yield UnreadableFrame(p.stem, Camera(1, 1, 0, 0, 1, 1), str(exc))
                continue
            try:
                yield Frame(read_image(p), cam, p.stem)
            except Exception as exc:
                log.warning("unreadable frame %s: %s", p, exc)
                yield UnreadableFrame(p.stem, cam, str(exc))
        if not watch:
            return
        if (folder / stop_marker).exists() and not ready:
            # one last look for images that were still being written
            pending = [p for p in folder.iterdir() if is_image(p) and p.name not in seen
                       and (only is None or p.stem in only)]
            if not pending:
                return
        if timeout is not None and time.monotonic() - last_new > timeout:
            log.info("frames_from_folder: no new image in %s for %.0f s: stopping", folder, timeout)
            return
        time.sleep(poll_s)
