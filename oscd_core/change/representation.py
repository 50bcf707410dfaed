"""The change representation R_change and the fusion loss L_SSF (METHOD.md §4).

R_change keeps R_ref's geometry frozen (means, scales, rotations, opacities) and
replaces colour by one learnable scalar d per Gaussian, with the official code's
semantics: c = max(0, 0.5 + 0.2821·d) (d = 0 at the start, so nothing is flagged),
m = Σ wᵢ cᵢ clamped to [0, 1], M̃ = sigmoid(m), binary mask m > 0.5, and
L_SSF = mean(C·(1 − M̃)) + log(1 + mean(M̃)²). With `fusion.value_sh_degree` 1 the value
also turns with the viewing direction (a degree-1 SH lobe, d of N×4): a surface behind an
added object can be changed from the views the object blocks and unchanged from the
others. `ChangeState` is the picklable
per-round state: d, its Adam moments and one `ChangeView` per localised frame
(cue map + the sparse blending weights W_view, so a step re-rasterises nothing).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch

from ..camera import Camera
from ..gaussians import C1 as SH_C1, Gaussians
from ..render import BlendWeights
from .config import FusionConfig
from .densify import Splits, effective_render
from .lobe import lobe_term
from .segments import SegmentVotes, complete, pixel_segments
from .snap import snap_mask
from .spill import ARRAYS, ViewCache


def frozen_geometry(gaussians: Gaussians) -> Gaussians:
    """R_ref's geometry with colours removed (degree-0 zero SH), detached, on the CPU."""
    g = gaussians.detach().to("cpu")
    return Gaussians(g.means.float(), g.log_scales.float(), g.quats.float(), g.opacity_logits.float(),
                     torch.zeros(len(g), 1, 3), g.ids)


def change_values(d: torch.Tensor, config: FusionConfig, at: tuple | None = None) -> torch.Tensor:
    """Per-Gaussian change value c = max(0, x), x = `pre_values`; with the direction lobe (d of
    N×4) also c ≤ max_value, since only d₀ is projected."""
    return activate(pre_values(d, config, at), config, lobe=d.dim() == 2)


def activate(x: torch.Tensor, config: FusionConfig, lobe: bool = False) -> torch.Tensor:
    """c from x: max(0, x), and with the direction `lobe` also min(x, max_value)."""
    if lobe and config.max_value is not None:
        return x.clamp(0.0, config.max_value)
    return torch.clamp_min(x, 0.0)


def pre_values(d: torch.Tensor, config: FusionConfig, at: tuple | None = None) -> torch.Tensor:
    """x = offset + scale·d (d of N); with the direction lobe (`value_sh_degree` 1, d of N×4) x =
    offset + scale·d₀ + value_sh_scale·Y₁·(dir·d₁…₃), dir the unit vectors from the Gaussians to
    one view's camera, `at` = (means, camera centre) (`ChangeState.lobe_at`); the constant term
    alone without one."""
    if d.dim() == 1:
        return config.value_offset + config.value_scale * d
    x = config.value_offset + config.value_scale * d[:, 0]
    if at is not None:
        x = x + lobe_term(at[0], at[1], d[:, 1:], lobe_weight(config))
    return x


def lobe_weight(config: FusionConfig) -> float:
    """k of the direction lobe's term k·(dir·d₁…₃): value_sh_scale × the degree-1 SH constant."""
    return config.value_sh_scale * SH_C1


def value_floor(config: FusionConfig) -> float:
    """The d at which c = offset + scale·d is just above 0 (`project_values`): a hair inside,
    so that the max's gradient mask (x ≥ 0) holds there in float32."""
    return (1e-6 - config.value_offset) / config.value_scale


def value_ceiling(config: FusionConfig) -> float:
    """The d at which c = `max_value` (set)."""
    return (config.max_value - config.value_offset) / config.value_scale


def supported_regions(mask: np.ndarray, support: np.ndarray, min_pixels: float) -> np.ndarray:
    """The 8-connected regions of `mask` that hold at least `min_pixels` (and at least one) pixels
    of `support` (H×W bool each)."""
    if not mask.any():
        return mask
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    count = np.bincount(labels[mask & support], minlength=n)
    keep = count >= max(1.0, min_pixels)
    keep[0] = False
    return keep[labels]


def ssf_loss(cue: torch.Tensor, m: torch.Tensor, regulariser: float = 1.0) -> torch.Tensor:
    """L_SSF(C, σ(clamp(m, 0, 1))) with the regulariser weighted by λ = `regulariser` (1: the
    paper; 0: only the data term, the paper's ablation)."""
    M = torch.sigmoid(m.clamp(0.0, 1.0))
    loss = (cue * (1.0 - M)).mean()
    if regulariser:
        loss = loss + float(regulariser) * torch.log1p(M.mean() ** 2)
    return loss


@dataclass
class ChangeView:
    """One localised frame in the fusion: its camera, flattened cue map C (H·W) and the
    sparse blending weights as CSR arrays of W (H·W × N) and Wᵀ (N × H·W), int32 indices;
    `guide`: frame and render as H·W·6 uint8 for the masks' edge snap (`snap.edge_guide`;
    empty when the snap is off)."""

    name: str
    camera: Camera
    cue: torch.Tensor
    crow: torch.Tensor
    col: torch.Tensor
    val: torch.Tensor
    crow_t: torch.Tensor
    col_t: torch.Tensor
    val_t: torch.Tensor
    n_gaussians: int
    guide: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.uint8))
    _W: torch.Tensor | None = field(default=None, repr=False, compare=False)
    _WT: torch.Tensor | None = field(default=None, repr=False, compare=False)
    # spilling (`spill.ViewCache`): the cache that holds the view, its key, its file once spilled
    _cache: Any = field(default=None, repr=False, compare=False)
    _key: int = field(default=-1, repr=False, compare=False)
    _nbytes: int = field(default=0, repr=False, compare=False)
    _file: str | None = field(default=None, repr=False, compare=False)
    _layout: list | None = field(default=None, repr=False, compare=False)
    _file_bytes: int = field(default=0, repr=False, compare=False)
    _mapped: bool = field(default=False, repr=False, compare=False)   # arrays are views of the spilled file

    def __getattr__(self, name: str):
        # only called when normal lookup fails: the arrays of a spilled view are read back
        d = self.__dict__
        if name in ARRAYS and d.get("_file") is not None and d.get("_cache") is not None:
            d["_cache"].load(self)
            if name in d:
                return d[name]
        if name == "guide":   # a view pickled or spilled before the edge snap existed has none
            return torch.zeros(0, dtype=torch.uint8)
        raise AttributeError(f"{type(self).__name__!s} has no attribute {name!r}")

    @property
    def height(self) -> int:
        return self.camera.height

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def n_pixels(self) -> int:
        return self.camera.height * self.camera.width

    @property
    def nnz(self) -> int:
        if self._layout is not None:
            return next(n for name, _, n, _ in self._layout if name == "val")
        return int(self.val.shape[0])

    @property
    def hot(self) -> bool:
        """True when the view's arrays are in RAM (not spilled, or read back)."""
        return "val" in self.__dict__

    @classmethod
    def from_weights(cls, name: str, camera: Camera, cue: torch.Tensor, bw: BlendWeights) -> "ChangeView":
        P, N = bw.height * bw.width, bw.n_gaussians
        pix, g, w = bw.pixel.long().cpu(), bw.gaussian.long().cpu(), bw.weight.float().cpu()
        if len(pix) > 1 and bool((pix[1:] < pix[:-1]).any()):   # BlendWeights come sorted by pixel
            order = torch.argsort(pix, stable=True)
            pix, g, w = pix[order], g[order], w[order]
        crow = torch.zeros(P + 1, dtype=torch.int64)
        crow[1:] = torch.cumsum(torch.bincount(pix, minlength=P), 0)
        ot = torch.argsort(g, stable=True)
        crow_t = torch.zeros(N + 1, dtype=torch.int64)
        crow_t[1:] = torch.cumsum(torch.bincount(g, minlength=N), 0)
        return cls(name, camera, cue.reshape(-1).float().contiguous(), crow.int(), g.int(), w.contiguous(),
                   crow_t.int(), pix[ot].int(), w[ot].contiguous(), N)

    @classmethod
    def from_csr(cls, name: str, camera: Camera, cue: torch.Tensor, csr) -> "ChangeView":
        """From W_view already in CSR form (`numba_backend.WeightsCSR`); Wᵀ by a counting sort."""
        crow_t, col_t, val_t = csr.transpose()
        t = torch.from_numpy
        return cls(name, camera, cue.reshape(-1).float().contiguous(), t(csr.crow).int(), t(csr.col), t(csr.val),
                   t(crow_t).int(), t(col_t), t(val_t), csr.n_gaussians)

    def matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(W, Wᵀ) as torch sparse CSR tensors (built once, not pickled). Marks the view as
        used in its `ViewCache` (read back first when it was spilled)."""
        if self._cache is not None:
            if not self.hot:
                self._cache.load(self)
            else:
                self._cache.touch(self)
        if self._W is None:
            P, N = self.n_pixels, self.n_gaussians
            warnings.filterwarnings("ignore", message="Sparse (CSR tensor support|invariant checks)")
            self._W = torch.sparse_csr_tensor(self.crow, self.col, self.val, (P, N))
            self._WT = torch.sparse_csr_tensor(self.crow_t, self.col_t, self.val_t, (N, P))
        return self._W, self._WT

    def render(self, values: torch.Tensor) -> torch.Tensor:
        """m = W·values (H·W, unclamped)."""
        W, _ = self.matrices()
        return torch.mv(W, values)

    def __getstate__(self):
        cache = self._cache
        if cache is not None and cache.folder is not None and self._file is None and self.hot:
            cache.write_now(self)         # a spilled round pickles its views by reference
        s = dict(self.__dict__)
        s["_W"] = s["_WT"] = None
        if s.get("_file") is not None:
            for a in ARRAYS:
                s.pop(a, None)
            s["_mapped"] = False
        return s

    def __setstate__(self, s):
        self.__dict__.update(s)


@dataclass
class ChangeState:
    """Per-round fusion state: frozen geometry, d (N; N×4 with the direction lobe, its constant
    term in column 0), Adam moments, the views seen so far. Picklable, so a later stage can
    continue refining from it."""

    geometry: Gaussians
    config: FusionConfig
    d: torch.Tensor
    exp_avg: torch.Tensor
    exp_avg_sq: torch.Tensor
    step: int = 0
    views: list[ChangeView] = field(default_factory=list)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    cache: ViewCache | None = None    # the hot views in RAM, the others spilled (`spill`)
    reservoir: list[int] = field(default_factory=list)   # the views online draws come from (`reservoir_views`)
    splits: Splits | None = None      # online densification's log (`densify`); d has one value per slot
    support: torch.Tensor | None = None   # per Gaussian: views that see it (`view_support`, `support_views`)
    support_upto: int = 0                 # ... counted over views[:support_upto]
    online: dict[int, np.ndarray] = field(default_factory=dict)   # view -> its online mask, bit-packed
    segments: np.ndarray | None = None    # per reference Gaussian: its object segment, −1 none (`segments`)
    votes: SegmentVotes | None = None     # the online masks' votes per segment so far

    @classmethod
    def create(cls, gaussians: Gaussians, config: FusionConfig | None = None) -> "ChangeState":
        cfg = config or FusionConfig()
        geo = frozen_geometry(gaussians)
        shape = (len(geo),) if cfg.value_sh_degree == 0 else (len(geo), 4)
        z = lambda: torch.zeros(shape, dtype=torch.float32)  # noqa: E731
        return cls(geo, cfg, z(), z(), z(), 0, [], np.random.default_rng(cfg.seed),
                   ViewCache(cfg.hot_views, cfg.scratch_dir))

    def add_view(self, view: ChangeView) -> None:
        """Append a view; a new one joins this state's `ViewCache` (spilled when it grows cold)
        and the reservoir of online draws (reservoir sampling: once full, view k replaces a
        random member with probability size/(k+1), so the members stay a uniform sample)."""
        k = len(self.views)
        if self.cache is None:
            self.cache = ViewCache(self.config.hot_views, self.config.scratch_dir)
        self.cache.begin_frame()
        size = self.config.reservoir_views
        if size > 0:
            if len(self.reservoir) < size:
                self.reservoir.append(k)
            else:
                j = int(self.rng.integers(0, k + 1))
                out = [k - 1] if k - 1 not in self.reservoir else []
                if j < size:
                    out.append(self.reservoir[j])
                    self.reservoir[j] = k
                # views no online draw will come back to leave RAM first (before the new one
                # joins, so the LRU does not evict a member of the reservoir)
                for i in set(out) - set(self.reservoir):
                    if self.views[i]._cache is not None:
                        self.views[i]._cache.release(self.views[i])
        if view._cache is None:
            self.cache.register(view)
        self.views.append(view)

    def __len__(self) -> int:
        return len(self.views)

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    def values(self, i: int | None = None) -> torch.Tensor:
        """c per Gaussian (slot), as view i sees it (with the direction lobe; without a view, its
        constant term)."""
        return change_values(self.d, self.config, None if i is None else self.lobe_at(self.views[i]))

    def lobe_at(self, view: ChangeView) -> tuple | None:
        """(means, camera centre) of `view` for the direction lobe (`pre_values`); None without it."""
        return (self.geometry.means, view.camera.center) if self.d.dim() == 2 else None

    def ensure_splits(self) -> Splits:
        """The round's split log (created at the first split)."""
        if self.splits is None:
            self.splits = Splits(self.geometry, self.config.hot_views)
        return self.splits

    def split_matrices(self, i: int):
        """(D_view, D_viewᵀ) of view i when Gaussians were split, else None (`densify`)."""
        if self.splits is None or not self.splits.batches:
            return None
        return self.splits.matrices(i, self.views[i])

    def render(self, i: int, values: torch.Tensor) -> torch.Tensor:
        """W_view · values at view i (H·W, unclamped), split Gaussians included."""
        return effective_render(self.views[i], values, self.split_matrices(i))

    def change_map(self, i: int) -> torch.Tensor:
        """m at view i (H×W, clamped to [0, 1])."""
        v = self.views[i]
        return self.render(i, self.values(i)).clamp(0, 1).reshape(v.height, v.width)

    def view_support(self) -> torch.Tensor:
        """Per reference Gaussian, how many of the views so far see it with at least one pixel's
        worth of blending weight (counted once per view, as views are appended)."""
        n = len(self.geometry)
        if self.support is None or self.support_upto > len(self.views):
            self.support, self.support_upto = torch.zeros(n), 0
        for v in self.views[self.support_upto:]:
            _, WT = v.matrices()
            self.support += (torch.mv(WT, torch.ones(v.n_pixels)) >= 1.0).float()
        self.support_upto = len(self.views)
        return self.support

    def __getstate__(self):
        s = dict(self.__dict__)
        s.pop("_step_scale", None)    # recomputed from the views when needed (`step_scale`)
        return s

    def step_scale(self) -> torch.Tensor | None:
        """The factor of each Adam step of d (`fusion.decay_views` K, `decay_power` p), shaped as
        d (a Gaussian's row repeats its factor): min(1, K / n)^p, n the views so far that see the
        Gaussian (a split child: the Gaussian it came from); None when off. Cached until a view
        joins, d changes shape or the setting changes; not pickled."""
        k = self.config.decay_views
        if k <= 0:
            return None
        key = (len(self.views), tuple(self.d.shape), k, self.config.decay_power)
        cached = self.__dict__.get("_step_scale")
        if cached is not None and cached[0] == key:
            return cached[1]
        n = self.view_support()
        if self.splits is not None:   # a split child counts the views of the Gaussian it came from
            n = n[self.splits.origin]
        scale = torch.clamp(k / n.clamp_min(1.0), max=1.0).pow_(self.config.decay_power).float()
        if self.d.dim() == 2:
            scale = scale[:, None].expand(self.d.shape)
        scale = scale.contiguous()
        self._step_scale = (key, scale)
        return scale

    def mask(self, i: int, rule: str | None = None, threshold: float | None = None) -> np.ndarray:
        """Binary change mask at view i (H×W bool): m > threshold (`mask_rule` 'fused'), or
        (1 − w)·m + w·C/2 > threshold with the view's own cue C and w = `cue_weight` ('fused_cue'),
        w raised towards 1 where few views have seen the pixel's Gaussians (`support_views`); m read
        as m / max(α, `alpha_floor`), the changed share of R_ref's opacity α there;
        never at pixels where R_ref's opacity is below `min_reference_alpha` (unobserved); only in
        regions that enough of the frame's own strongly changed pixels support (`support_cue`); its
        boundary snapped to the edges of the frame and the render (`snap_radius`, views with a guide).
        `threshold`: default `mask_threshold` (online masks: `FusionConfig.online_threshold`)."""
        rule = rule or self.config.mask_rule
        v = self.views[i]
        alpha = self.reference_alpha(i) if self.config.support_views > 0 or self.config.min_reference_alpha > 0 \
            or self.config.alpha_floor < 1.0 else None
        if self.config.alpha_floor < 1.0:
            m = (self.render(i, self.values(i)).reshape(v.height, v.width)
                 / alpha.clamp_min(self.config.alpha_floor)).clamp(0.0, 1.0)
        else:
            m = self.change_map(i)
        if rule == "fused_cue":
            w = self.config.cue_weight
            k = self.config.support_views
            if k > 0:
                trust = torch.clamp(self.view_support() / k, max=1.0)
                s = (v.render(trust).reshape(v.height, v.width) / alpha.clamp_min(1e-6)).clamp(0.0, 1.0)
                w = 1.0 - (1.0 - w) * s
            m = (1.0 - w) * m + w * 0.5 * v.cue.reshape(v.height, v.width)
        elif rule != "fused":
            raise ValueError(f"unknown mask rule {rule!r}; choose 'fused' or 'fused_cue'")
        mask = m > (self.config.mask_threshold if threshold is None else threshold)
        observed = alpha.numpy() >= self.config.min_reference_alpha if self.config.min_reference_alpha > 0 else None
        mask = mask.numpy()
        if observed is not None:
            mask &= observed
        if self.config.support_cue > 0:
            mask = supported_regions(mask, v.cue.reshape(v.height, v.width).numpy() > self.config.support_cue,
                                     self.config.support_share * mask.size)
        if self.config.snap_radius > 0 and v.guide.numel():
            r = max(1, round(self.config.snap_radius * max(v.height, v.width)))
            mask = snap_mask(mask, v.guide, r, self.config.snap_eps, compiled=self.config.compiled)
            if observed is not None:
                mask &= observed
        return mask

    def online_mask(self, i: int, rule: str | None = None) -> np.ndarray:
        """View i's online mask: `mask` at the online threshold, kept for the refined masks
        (`keep_online`) and completed to whole segments by the votes of the views up to i
        (`fusion.segment_fill`; its own mask votes, the completion does not)."""
        mask = self.mask(i, rule, threshold=self.config.online_threshold())
        self.keep_online(i, mask)
        if self.config.segment_fill is None or self.segments is None:
            return mask
        labels = self.pixel_segments(i)
        if self.votes is None:
            self.votes = SegmentVotes(int(self.segments.max()) + 1)
        self.votes.add(labels, mask)
        return complete(mask, labels, self.votes.whole(self.config.segment_fill))

    def pixel_segments(self, i: int) -> np.ndarray:
        """The segment of each pixel of view i (H·W int32, −1: none; `segments.pixel_segments`)."""
        return pixel_segments(self.views[i], self.segments, self.config.segment_min_weight, self.config.compiled)

    def complete_masks(self, masks: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """`masks` of all views (by name) completed to whole segments by their own votes
        (`fusion.segment_fill`; unchanged when it is off)."""
        if self.config.segment_fill is None or self.segments is None:
            return masks
        return self._whole_segments(masks, {v.name: self._labels(i) for i, v in enumerate(self.views)
                                            if v.name in masks})

    def _labels(self, i: int) -> np.ndarray:
        """`pixel_segments` of view i, as int16 when the segments allow (kept for a round's views)."""
        labels = self.pixel_segments(i)
        return labels.astype(np.int16) if len(self.segments) and self.segments.max() < 2 ** 15 - 1 else labels

    def _whole_segments(self, masks: dict[str, np.ndarray], labels: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        votes = SegmentVotes(int(self.segments.max()) + 1)
        for name, lab in labels.items():
            votes.add(lab, masks[name])
        whole = votes.whole(self.config.segment_fill)
        return {name: complete(m, labels[name], whole) if name in labels else m for name, m in masks.items()}

    def reference_alpha(self, i: int) -> torch.Tensor:
        """R_ref's accumulated opacity at view i (H×W): the row sums of W_view (the weights
        kept, ≥ `min_weight`)."""
        v = self.views[i]
        return v.render(torch.ones(v.n_gaussians)).reshape(v.height, v.width)

    def masks(self, rule: str | None = None) -> dict[str, np.ndarray]:
        return {v.name: self.mask(i, rule) for i, v in enumerate(self.views)}

    def keep_online(self, i: int, mask: np.ndarray) -> None:
        """Remember view i's online mask (bit-packed, H·W/8 bytes) when refined masks keep it
        (`refine_keeps_online`)."""
        if self.config.refine_keeps_online:
            self.__dict__.setdefault("online", {})[i] = np.packbits(mask.reshape(-1))

    def kept_online_masks(self) -> dict[str, np.ndarray]:
        """The online masks kept by `keep_online` (before their completion to whole segments), by name."""
        out = {}
        for i, packed in self.__dict__.get("online", {}).items():
            v = self.views[i]
            out[v.name] = np.unpackbits(packed, count=v.n_pixels).astype(bool).reshape(v.height, v.width)
        return out

    def refined_masks(self, whole_segments: bool = True) -> dict[str, np.ndarray]:
        """The masks after refinement: the state's, united with each view's online mask where
        one was kept (`refine_keeps_online`), completed to whole segments (`complete_masks`)
        unless `whole_segments` is False."""
        kept = self.kept_online_masks() if self.config.refine_keeps_online else {}
        fill = whole_segments and self.config.segment_fill is not None and self.segments is not None
        masks, labels = {}, {}
        for i, v in enumerate(self.views):       # one pass: a spilled view is read back once
            m = self.mask(i)
            masks[v.name] = m | kept[v.name] if v.name in kept else m
            if fill:
                labels[v.name] = self._labels(i)
        return self._whole_segments(masks, labels) if fill else masks

    def drop_lobe(self) -> None:
        """One value per Gaussian from here on: d, its Adam moments and the config keep the lobe's
        constant term only (`value_sh_degree` 0). The values at every view become the lobe's
        constant term, c = offset + scale·d₀ clipped to [0, max_value]."""
        if self.d.dim() == 1:      # already one value (splits never have a lobe: FusionConfig)
            return
        self.d, self.exp_avg, self.exp_avg_sq = (t[:, 0].clone() for t in (self.d, self.exp_avg, self.exp_avg_sq))
        self.config = self.config.model_copy(update={"value_sh_degree": 0})

    def fork(self) -> "ChangeState":
        """An independent copy of the optimisation state that shares the (read-only) views."""
        import copy

        return ChangeState(self.geometry, self.config.model_copy(), self.d.clone(), self.exp_avg.clone(),
                           self.exp_avg_sq.clone(), self.step, list(self.views), copy.deepcopy(self.rng), self.cache,
                           list(self.reservoir), None if self.splits is None else self.splits.copy(),
                           None if self.support is None else self.support.clone(), self.support_upto,
                           dict(self.__dict__.get("online", {})), self.__dict__.get("segments"),
                           copy.deepcopy(self.__dict__.get("votes")))

    def reset(self) -> None:
        """Forget the optimisation (d and Adam moments to zero, splits undone); keep the views."""
        n = len(self.geometry)
        self.splits = None
        self.d, self.exp_avg, self.exp_avg_sq = self.d[:n].clone(), self.exp_avg[:n].clone(), self.exp_avg_sq[:n].clone()
        for t in (self.d, self.exp_avg, self.exp_avg_sq):
            t.zero_()
        self.step = 0
        self.rng = np.random.default_rng(self.config.seed)
        self.votes = None
