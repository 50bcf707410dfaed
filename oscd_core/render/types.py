"""Data types returned by the rasteriser backends (one contract for all of them)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RenderOutput:
    """One rendered view.

    color: H×W×C (C = 3 for SH colours, or the width of `override_color`),
    alpha: H×W accumulated opacity, depth: H×W expected depth (Σ wᵢ zᵢ, not normalised
    by alpha), radii: N screen radius in pixels (0 = not rendered), visible: N bool,
    means2d: N×2 pixel-space means (has `.grad` after backward when it required grad;
    density control reads it), n_pairs: number of composited (pixel, Gaussian) pairs.
    """

    color: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor
    radii: torch.Tensor
    visible: torch.Tensor
    means2d: torch.Tensor
    n_pairs: int = 0


@dataclass
class BlendWeights:
    """Sparse blending weights of one view: m(p) = Σᵢ w(p, i) · cᵢ (METHOD.md §4).

    pixel: P int64 flat pixel index (y·W + x), gaussian: P int64 row index into the
    Gaussian set, weight: P float32 = Tᵢ αᵢ; triples sorted by pixel then depth.
    """

    pixel: torch.Tensor
    gaussian: torch.Tensor
    weight: torch.Tensor
    height: int
    width: int
    n_gaussians: int

    def __len__(self) -> int:
        return int(self.weight.shape[0])

    def render(self, values: torch.Tensor) -> torch.Tensor:
        """Blend per-Gaussian `values` (N or N×C) into an H×W (or H×W×C) image."""
        v = values[self.gaussian]
        w = self.weight if v.dim() == 1 else self.weight[:, None]
        shape = (self.height * self.width,) + tuple(values.shape[1:])
        out = torch.zeros(shape, dtype=values.dtype, device=values.device)
        out.index_add_(0, self.pixel, w.to(values.dtype) * v)
        return out.reshape((self.height, self.width) + tuple(values.shape[1:]))

    def to_sparse_csr(self) -> torch.Tensor:
        """The (H·W)×N sparse matrix W_view (CSR) so that m = W_view @ c."""
        idx = torch.stack([self.pixel, self.gaussian])
        coo = torch.sparse_coo_tensor(idx, self.weight, (self.height * self.width, self.n_gaussians))
        return coo.coalesce().to_sparse_csr()
