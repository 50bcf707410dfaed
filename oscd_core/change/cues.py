"""Change cues between a real frame and the reference rendered at its pose (METHOD.md §3).

Pixel cue C_pix, one of:
- `texture` (default, measured best on the dev suite): the texture residual of the
  log-ratio image D = log(I_inf + ε) − log(I_ren + ε), Σ_c |D_c − median₃ₓ₃(D_c)| averaged
  over the 11×11 Gaussian window, plus the windowed chromaticity difference. A shadow, a
  moved light or an exposure change multiplies the image by a smooth gain, so D is flat
  or a clean step that the median keeps; a new object, texture or paint is not;
- `invariant`: 1 − SSIM's structure term plus the chromaticity difference;
- `l1_dssim`: the paper's 0.8·|I_inf − I_ren|₁ (mean over channels) + 0.2·(1 − SSIM)
  with an 11×11 Gaussian window (σ = 1.5, kornia).
C_pix is min–max normalised with its `pixel_quantile` quantile as the max (clipped),
over a range of at least `pixel_floor`, so a frame without changes keeps a low cue.
Feature cue C_feat = Σ_d |f_inf − f_ren| on a dense feature grid, bilinearly
upsampled, f_inf of the frame relit to the render's local brightness (`relit`;
`feature_relight_sigma` 0 = the frame as captured: dense features are not invariant to
a shadow's gain), min–max normalised on its own (the official code re-normalises C_feat with
C_pix's range, an apparent bug) over a range of at least `feature_floor`. Colour cue C_col (this
project; `colour_floor` 0 = off, the paper): the windowed chromaticity difference, normalised like
C_pix over a range of at least `colour_floor`. C = C_pix + max(C_feat, C_col): the dense features
see luminance, so a repaint that keeps the brightness would otherwise have C_pix alone. With
`colour_match` "gain" both chromaticity terms compare the render with the frame taken to its white
balance (`matched_gains`, one gain per channel for the whole frame): a round's white balance moves
every pixel's chromaticity, a repaint only its object's. Optionally
(`feature_texture_gate`, off in every preset) C_feat is damped where the frame is much darker than
the render and C_pix is low: a shadow an added object casts keeps the ground's texture; with
`feature_gate_region` "unsegmented" only at pixels of no object segment of R_ref (the ground, walls,
façades: where shadows fall, while a repaint changes an object). Dense
features come from plug-ins chosen by name: `xfeat` (default), `sam2`, `none`.
"""

from __future__ import annotations

import logging
import math
import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InputError
from ..features import FeatureConfig, as_float_rgb, get_extractor
from ..metrics import ssim_map
from .config import CueConfig

log = logging.getLogger(__name__)


def _to_chw(image) -> torch.Tensor:
    """H×W×3 array/tensor in [0, 1] → 1×3×H×W float32 tensor."""
    if isinstance(image, torch.Tensor):
        t = image.detach().float()
        if t.dim() == 3 and t.shape[-1] == 3:
            t = t.permute(2, 0, 1)
        return t[None].contiguous()
    return torch.from_numpy(np.ascontiguousarray(as_float_rgb(image))).permute(2, 0, 1)[None]


def minmax(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Min–max normalisation to [0, 1] of one map."""
    lo, hi = x.min(), x.max()
    return (x - lo) / (hi - lo + eps)


def robust_minmax(x: torch.Tensor, q: float = 1.0, eps: float = 1e-8, floor: float = 0.0) -> torch.Tensor:
    """Min–max normalisation with the q-quantile as the max, clipped to [0, 1] (q = 1: min–max);
    the range is at least `floor`, so a map of small values stays small."""
    if q >= 1.0 and floor <= 0.0:
        return minmax(x, eps)
    flat = x.reshape(-1)
    lo = flat.min()
    hi = flat.max() if q >= 1.0 else torch.kthvalue(flat, int(round(q * (flat.numel() - 1))) + 1).values
    return ((x - lo) / ((hi - lo).clamp_min(floor) + eps)).clamp(0.0, 1.0)


def _blur(x: torch.Tensor, window: int, sigma: float) -> torch.Tensor:
    """Separable Gaussian window (reflect borders, the edge pixel not repeated) over every channel
    of a 1×C×H×W tensor, computed on the CPU in float32: OpenCV's filter plane by plane with the
    normalised kernel of kornia's `gaussian_blur2d` (tested against it to float32 rounding),
    1.5–9× faster than it at 320×240."""
    import cv2

    kernel = cv2.getGaussianKernel(window, sigma, cv2.CV_64F).astype(np.float32)
    planes = x.detach().to("cpu", torch.float32).reshape(-1, *x.shape[-2:]).contiguous().numpy()
    out = np.empty_like(planes)
    for i, plane in enumerate(planes):
        cv2.sepFilter2D(plane, cv2.CV_32F, kernel, kernel, dst=out[i], borderType=cv2.BORDER_REFLECT_101)
    return torch.from_numpy(out).reshape(x.shape).to(x.device)


def structure_map(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """SSIM's structure term s = (σ_ab + C₃)/(σ_a σ_b + C₃), C₃ = (0.03)²/2, per pixel (mean over
    channels) with the same Gaussian window: a local gain (shadow, exposure) leaves it at 1."""
    C = a.shape[1]
    m = _blur(torch.cat([a, b, a * a, b * b, a * b], 1), window, sigma)   # one separable pass
    ma, mb, saa, sbb, sab = m.split(C, 1)
    va = (saa - ma * ma).clamp_min(0)
    vb = (sbb - mb * mb).clamp_min(0)
    cab = sab - ma * mb
    c3 = 0.5 * 0.03 ** 2
    return ((cab + c3) / (torch.sqrt(va * vb) + c3)).mean(1)[0]


def relit(image: torch.Tensor, target: torch.Tensor, sigma: float, eps: float = 0.02,
          max_gain: float = 3.0) -> torch.Tensor:
    """`image` (1×3×H×W) times the smooth luminance gain g = (L̄_target + eps)/(L̄_image + eps), L̄ the
    channel mean blurred by a Gaussian of `sigma` px, g clipped to [1/max_gain, max_gain]: the frame
    brought to the render's local brightness. A shadow, a moved light or an exposure change is such a
    gain, so it leaves the relit frame like the render; new texture or shape is not. One gain for
    all channels, so a change of colour stays."""
    k = 2 * math.ceil(3 * sigma) + 1
    lum = _blur(torch.cat([image.mean(1, keepdim=True), target.mean(1, keepdim=True)], 1), k, sigma)
    gain = ((lum[:, 1:] + eps) / (lum[:, :1] + eps)).clamp(1.0 / max_gain, max_gain)
    return (image * gain).clamp(0.0, 1.0)


def matched_gains(image: torch.Tensor, target: torch.Tensor, dark: float = 0.05, stride: int = 2) -> torch.Tensor:
    """`image` (1×3×H×W) times one gain per channel, the median of target_c / image_c over the pixels
    brighter than `dark` in both (every `stride`-th row and column): a white balance or exposure change
    of the whole frame (von Kries), fitted by a median so that a changed region of less than half the
    frame does not move it."""
    x = image[0, :, ::stride, ::stride].reshape(3, -1).detach().cpu().numpy()
    y = target[0, :, ::stride, ::stride].reshape(3, -1).detach().cpu().numpy()
    ok = (x.min(0) > dark) & (y.min(0) > dark)
    if int(ok.sum()) < 16:
        return image
    g = np.median(y[:, ok] / x[:, ok], axis=1).astype(np.float32)
    return (image * torch.from_numpy(g).to(image).view(1, 3, 1, 1)).clamp(0.0, 1.0)


def chromaticity_difference(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5,
                            eps: float = 0.05) -> torch.Tensor:
    """Σ_c |a_c/Σa − b_c/Σb| (H×W), averaged over the Gaussian window: a change of colour, not of
    brightness (a shadow or exposure change scales all channels alike). `eps` damps dark pixels."""
    ca = a / (a.sum(1, keepdim=True) + eps)
    cb = b / (b.sum(1, keepdim=True) + eps)
    return _blur((ca - cb).abs(), window, sigma).sum(1)[0]


def _median3(x: torch.Tensor) -> torch.Tensor:
    """3×3 median of every channel of a 1×C×H×W float tensor (OpenCV, replicated borders)."""
    import cv2

    a = x[0].detach().float().cpu().numpy()
    return torch.from_numpy(np.stack([cv2.medianBlur(np.ascontiguousarray(ch), 3) for ch in a]))[None].to(x)


def texture_residual(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5,
                     pre_sigma: float = 0.7, eps: float = 0.05) -> torch.Tensor:
    """Texture of the log-ratio image (H×W): D = log(ã + eps) − log(b̃ + eps) of the two
    images smoothed by `pre_sigma`, R = Σ_c |D_c − median₃ₓ₃(D_c)|, averaged over the Gaussian
    window. A smooth or piecewise-constant gain (shadow, light, exposure) leaves R ≈ 0."""
    if pre_sigma > 0:
        k = 2 * math.ceil(3 * pre_sigma) + 1
        a, b = _blur(torch.cat([a, b], 1), k, pre_sigma).split(a.shape[1], 1)
    d = torch.log(a.clamp_min(0) + eps) - torch.log(b.clamp_min(0) + eps)
    r = (d - _median3(d)).abs().sum(1, keepdim=True)
    return _blur(r, window, sigma)[0, 0]


def _pixel_cue(a: torch.Tensor, b: torch.Tensor, cfg: CueConfig, want_ssim: bool = True,
               chroma: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(C_pix before normalisation, SSIM map or None) of two 1×3×H×W images. `chroma`: their
    chromaticity difference when already computed (the colour cue uses it too)."""
    s = ssim_map(a, b, cfg.ssim_window) if want_ssim or cfg.pixel_cue == "l1_dssim" else None
    if cfg.pixel_cue in ("texture", "invariant") and chroma is None:
        chroma = chromaticity_difference(a, b, cfg.ssim_window, cfg.ssim_sigma)
    if cfg.pixel_cue == "texture":
        c = texture_residual(a, b, cfg.ssim_window, cfg.ssim_sigma, cfg.texture_sigma, cfg.texture_eps)
        return c + cfg.chroma_weight * chroma, s
    if cfg.pixel_cue in ("structure", "invariant"):
        c = (1.0 - structure_map(a, b, cfg.ssim_window, cfg.ssim_sigma)).clamp_min(0)
        if cfg.pixel_cue == "invariant":
            c = c + cfg.chroma_weight * chroma
        return c, s
    l1 = (a - b).abs().mean(1)[0]
    return cfg.l1_weight * l1 + cfg.dssim_weight * (1.0 - s), s


def _normalise_pixel(c: torch.Tensor, cfg: CueConfig) -> torch.Tensor:
    """C_pix normalised as `cfg` says (quantile max, range floor; defaults by cue kind)."""
    q, floor = cfg.pixel_normaliser()
    return robust_minmax(c, q, cfg.eps, floor)


def pixel_cue(inference, rendered, config: CueConfig | None = None, normalise: bool = True) -> torch.Tensor:
    """C_pix (H×W), normalised (min–max with the `pixel_quantile` quantile as the max):
    `l1_dssim` = l1_weight·mean_c|I_inf − I_ren| + dssim_weight·(1 − SSIM) (the paper),
    `structure` = 1 − SSIM's structure term, `invariant` = structure + chroma_weight·
    chromaticity difference, `texture` = log-ratio texture residual + the same chroma term."""
    cfg = config or CueConfig()
    a, b = _to_chw(inference), _to_chw(rendered)
    if a.shape != b.shape:
        raise InputError(f"pixel cue: image {tuple(a.shape[2:])} and render {tuple(b.shape[2:])} differ in size")
    c, _ = _pixel_cue(a, b, cfg, want_ssim=False)
    return _normalise_pixel(c, cfg) if normalise else c


# ---------------------------------------------------------------------------------------
# dense feature plug-ins
# ---------------------------------------------------------------------------------------
class DenseFeatures(ABC):
    """A dense feature extractor for the feature cue: image → h×w×C map covering it."""

    name = "base"

    @abstractmethod
    def __call__(self, image: np.ndarray) -> torch.Tensor:
        """h×w×C features of an H×W×3 float image in [0, 1]; the grid covers the whole image
        (cells may extend past it when the extractor pads: see `valid_fraction`)."""

    def valid_fraction(self, width: int, height: int) -> tuple[float, float]:
        """Fraction (x, y) of the feature grid that covers the image (1 unless padded)."""
        return 1.0, 1.0


class XFeatDense(DenseFeatures):
    """XFeat's dense 64-d descriptor map, L2-normalised per cell: 1/8 of its input, which is
    the image enlarged by `feature_upsample` (2 → a map at 1/4 of the image resolution)."""

    name = "xfeat"

    def __init__(self, config: CueConfig):
        fc = FeatureConfig(device=config.device, max_side=config.feature_max_side)
        self.extractor = get_extractor(fc)
        self.upsample = float(config.feature_upsample)

    def __call__(self, image: np.ndarray) -> torch.Tensor:
        if self.upsample != 1.0:
            import cv2

            h, w = image.shape[:2]
            image = cv2.resize(np.ascontiguousarray(image), (round(w * self.upsample), round(h * self.upsample)),
                               interpolation=cv2.INTER_LINEAR if self.upsample > 1 else cv2.INTER_AREA)
        return self.extractor.dense(image).float().cpu()


class Sam2Dense(DenseFeatures):
    """SAM2 image-encoder features (sam2.1-hiera-tiny: the 256×64×64 level) through
    `transformers`, from a local folder or the HuggingFace cache — never a download.
    Input: ImageNet-normalised, aspect kept, zero-padded to a square (not the official
    code's distorted nearest resize)."""

    name = "sam2"
    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, config: CueConfig, model=None):
        self.config = config
        self.size = int(config.sam2_input_size)
        if config.device == "cuda" and not torch.cuda.is_available():
            raise InputError("the SAM2 cue asks for device 'cuda' but CUDA is not available; use the cpu preset")
        self.device = torch.device(config.device)
        self.model = model if model is not None else self._load(config.sam2_model)
        self.model.to(self.device).eval()
        self._pad = (1.0, 1.0)

    @staticmethod
    def _load(name: str):
        try:
            from transformers import Sam2Model
        except Exception as exc:
            raise InputError(f"the 'sam2' feature cue needs the 'transformers' package ({exc}); "
                             "pip install transformers, or use --feature xfeat") from exc
        try:
            return Sam2Model.from_pretrained(name, local_files_only=True)
        except Exception as exc:
            raise InputError(f"SAM2 weights {name!r} are not available locally ({exc}); point "
                             "cues.sam2_model at a local folder or put them in the HuggingFace cache") from exc

    def _prepare(self, image: np.ndarray) -> tuple[torch.Tensor, tuple[float, float]]:
        x = _to_chw(image)
        h, w = x.shape[2:]
        s = self.size / max(h, w)
        nh, nw = max(1, round(h * s)), max(1, round(w * s))
        x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False, antialias=s < 1)
        mean = torch.tensor(self.MEAN).view(1, 3, 1, 1)
        std = torch.tensor(self.STD).view(1, 3, 1, 1)
        x = (x - mean) / std
        out = torch.zeros(1, 3, self.size, self.size)
        out[:, :, :nh, :nw] = x
        return out, (nw / self.size, nh / self.size)

    @torch.inference_mode()
    def __call__(self, image: np.ndarray) -> torch.Tensor:
        x, self._pad = self._prepare(image)
        p = next(self.model.parameters())
        emb = self.model.get_image_embeddings(x.to(device=self.device, dtype=p.dtype))
        f = emb[self.config.sam2_level] if isinstance(emb, (list, tuple)) else emb
        return f[0].permute(1, 2, 0).float().cpu()

    def valid_fraction(self, width: int, height: int) -> tuple[float, float]:
        s = self.size / max(width, height)
        return min(1.0, round(width * s) / self.size), min(1.0, round(height * s) / self.size)


class NoFeatures(DenseFeatures):
    """No feature cue: C = C_pix."""

    name = "none"

    def __init__(self, config: CueConfig | None = None):
        self.config = config

    def __call__(self, image: np.ndarray) -> torch.Tensor:
        return torch.zeros(1, 1, 1)


DENSE_FEATURES: dict[str, type[DenseFeatures]] = {"xfeat": XFeatDense, "sam2": Sam2Dense, "none": NoFeatures}
_CACHE: dict[tuple, DenseFeatures] = {}
_LOCK = threading.Lock()


def get_dense_features(config: CueConfig | None = None) -> DenseFeatures:
    """The dense feature plug-in named by `config.feature` (cached per configuration)."""
    cfg = config or CueConfig()
    if cfg.feature not in DENSE_FEATURES:
        raise InputError(f"unknown feature cue {cfg.feature!r}; choose one of {sorted(DENSE_FEATURES)}")
    key = (cfg.feature, cfg.device, cfg.feature_max_side, cfg.feature_upsample, cfg.sam2_model, cfg.sam2_input_size)
    with _LOCK:
        if key not in _CACHE:
            _CACHE[key] = DENSE_FEATURES[cfg.feature](cfg)
        return _CACHE[key]


def feature_cue(f_inf: torch.Tensor, f_ren: torch.Tensor, height: int, width: int,
                valid: tuple[float, float] = (1.0, 1.0), eps: float = 1e-8, normalise: bool = True,
                floor: float = 0.0) -> torch.Tensor:
    """C_feat (H×W): Σ_d |f_inf − f_ren| on the h×w grid, the part covering the image
    (`valid` fractions) bilinearly upsampled to H×W, min–max normalised over a range of at
    least `floor`."""
    d = (f_inf - f_ren).abs().sum(-1)
    gh, gw = d.shape
    vh, vw = max(1, round(gh * valid[1])), max(1, round(gw * valid[0]))
    d = d[:vh, :vw]
    up = F.interpolate(d[None, None], size=(height, width), mode="bilinear", align_corners=False)[0, 0]
    return robust_minmax(up, 1.0, eps, floor) if normalise else up


def edge_aware(cue: torch.Tensor, inference: torch.Tensor, rendered: torch.Tensor, radius: int,
               eps: float, subsample: int = 1) -> torch.Tensor:
    """`cue` (H×W in [0, 1]) refitted to the edges of the frame and the render (1×3×H×W each): the
    guided filter (`snap.guided_filter`, compiled) with both images as a 6-channel guide, clipped to
    [0, 1]. In each (2·radius+1)² window the cue becomes an affine function of the two images'
    colours, so a cue upsampled from a coarse grid stops at the object's outline instead of spilling
    past it (`feature_guide_radius`). `subsample`: the fast guided filter's shrinking."""
    from . import snap

    guide = torch.cat([inference[0], rendered[0]], 0).detach().cpu().double()
    p = cue.detach().cpu().double()
    if snap._fast_guided is not None:
        out = torch.from_numpy(snap.fast_guided_filter(guide.numpy(), p.numpy(), radius, eps, subsample))
    else:  # pragma: no cover - numba is a dependency
        out = snap.guided_filter(guide, p, radius, eps, subsample)
    return out.float().clamp_(0.0, 1.0).to(cue.device)


@dataclass
class ChangeCues:
    """The cue maps of one frame (H×W float32): C_pix, C_feat, C = C_pix + w·max(C_feat, C_col)
    and C_col (None when `colour_floor` is 0: C = C_pix + w·C_feat)."""

    pixel: torch.Tensor
    feature: torch.Tensor
    combined: torch.Tensor
    ssim: torch.Tensor | None = None   # raw SSIM map (the MV3DCD baseline thresholds it)
    colour: torch.Tensor | None = None

    def numpy(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k).numpy() for k in ("pixel", "feature", "combined", "colour")
                if getattr(self, k) is not None}


def compute_cues(inference, rendered, config: CueConfig | None = None,
                 features: DenseFeatures | None = None, keep_ssim: bool = False,
                 inference_features: torch.Tensor | None = None,
                 gate_region: torch.Tensor | np.ndarray | None = None) -> ChangeCues:
    """C_pix, C_feat, C_col (when `colour_floor` > 0) and C of a frame against the reference
    rendered at its pose.
    `inference_features`: the frame's dense map when already computed (the localiser's
    XFeat pass gives it), else it is extracted here; with `feature_relight_sigma` the
    features are those of the frame relit to the render's local brightness (`relit`).
    `gate_region`: the pixels (H×W bool) where `feature_texture_gate` may act (None: all)."""
    cfg = config or CueConfig()
    a, b = _to_chw(inference), _to_chw(rendered)
    if a.shape != b.shape:
        raise InputError(f"cues: image {tuple(a.shape[2:])} and render {tuple(b.shape[2:])} differ in size")
    H, W = a.shape[2:]
    chroma = None    # the chroma term of C_col, and of C_pix when the gain must reach it too
    if cfg.colour_floor > 0 or (cfg.colour_match == "gain" and cfg.pixel_cue in ("texture", "invariant")):
        am = matched_gains(a, b) if cfg.colour_match == "gain" else a
        chroma = chromaticity_difference(am, b, cfg.ssim_window, cfg.ssim_sigma)
    c, s = _pixel_cue(a, b, cfg, want_ssim=keep_ssim, chroma=chroma)
    cpix = _normalise_pixel(c, cfg)
    ccol = robust_minmax(chroma, cfg.pixel_quantile, cfg.eps, cfg.colour_floor) if cfg.colour_floor > 0 else None
    ext = features if features is not None else get_dense_features(cfg)
    if isinstance(ext, NoFeatures) or cfg.feature_weight == 0:
        cfeat = torch.zeros_like(cpix)
    else:
        if cfg.feature_relight_sigma > 0:
            ia = relit(a, b, cfg.feature_relight_sigma)[0].permute(1, 2, 0).numpy()
            inference_features = None   # a dense map of the frame as captured is not that of the relit one
        else:
            ia = a[0].permute(1, 2, 0).numpy()
        ib = b[0].permute(1, 2, 0).numpy()
        fa = ext(ia) if inference_features is None else inference_features.float().cpu()
        fb = ext(ib)
        cfeat = feature_cue(fa, fb, H, W, ext.valid_fraction(W, H), cfg.eps, floor=cfg.feature_range_floor())
        if cfg.feature_guide_radius > 0:
            cfeat = edge_aware(cfeat, a, b, cfg.feature_guide_radius, cfg.feature_guide_eps,
                               cfg.feature_guide_subsample)
    if cfg.feature_texture_gate > 0:
        gate = (cpix / cfg.feature_texture_gate).clamp(max=1.0)
        if cfg.feature_gate_max_ratio > 0:
            lum = _blur(torch.cat([a.mean(1, keepdim=True), b.mean(1, keepdim=True)], 1), cfg.ssim_window,
                        cfg.ssim_sigma)[0]
            gate = torch.where(lum[0] + 0.02 < cfg.feature_gate_max_ratio * (lum[1] + 0.02), gate, 1.0)
        if gate_region is not None:
            gate = torch.where(torch.as_tensor(gate_region, dtype=torch.bool).reshape(H, W), gate, 1.0)
        cfeat = cfeat * gate
    comb = cpix + cfg.feature_weight * (cfeat if ccol is None else torch.maximum(cfeat, ccol))
    return ChangeCues(cpix, cfeat, comb, s if keep_ssim else None, ccol)
