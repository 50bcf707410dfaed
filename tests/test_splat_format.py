"""The `.splat` writer (antimatter15's 32-byte layout): round trip, order, activated values."""

import numpy as np
import pytest
import torch

from oscd_core.gaussians import Gaussians, rgb_to_sh
from oscd_core.splat_format import RECORD, decode_splat, encode_splat, gaussians_to_splat


def _checkerboard():
    x, y = np.meshgrid(*[np.linspace(-2, 2, 20)] * 2)
    n = x.size
    rgb = np.where(((x > 0) ^ (y > 0)).ravel()[:, None], [0.3, 0.6, 0.3], [0.5, 0.5, 0.45])
    return Gaussians(means=torch.tensor(np.stack([x.ravel(), y.ravel(), 0 * x.ravel()], 1), dtype=torch.float32),
                     log_scales=torch.full((n, 3), float(np.log(0.06))), quats=torch.tensor([[1.0, 0, 0, 0]] * n),
                     opacity_logits=torch.full((n,), 3.0), sh=rgb_to_sh(torch.tensor(rgb, dtype=torch.float32))[:, None],
                     ids=torch.arange(n))


def test_splat_format_round_trips_and_sorts_by_size_times_opacity():
    rng = np.random.default_rng(3)
    n = 500
    means = rng.normal(size=(n, 3)).astype(np.float32)
    scales = np.exp(rng.normal(-3, 0.5, (n, 3))).astype(np.float32)
    quats = rng.normal(size=(n, 4))
    rgb, alpha = rng.random((n, 3)), rng.random(n)
    data = encode_splat(means, scales, quats, rgb, alpha)
    assert RECORD.itemsize == 32 and len(data) == 32 * n
    out = decode_splat(data)
    order = np.argsort(-(scales.astype(np.float64).prod(1) * alpha), kind="stable")
    np.testing.assert_array_equal(out["means"], means[order])  # float32: exact
    np.testing.assert_array_equal(out["scales"], scales[order])
    np.testing.assert_allclose(out["rgb"], rgb[order], atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(out["opacities"], alpha[order], atol=0.5 / 255 + 1e-6)
    q = quats[order] / np.linalg.norm(quats[order], axis=1, keepdims=True)
    np.testing.assert_allclose(out["quats"], q, atol=1 / 128 + 1e-6)  # +1 maps to 256, kept at 255
    with pytest.raises(ValueError, match="32-byte"):
        decode_splat(data[:-1])


def test_gaussians_to_splat_uses_activated_values():
    g = _checkerboard()
    out = decode_splat(gaussians_to_splat(g))
    assert len(out["means"]) == len(g)
    np.testing.assert_allclose(out["scales"], 0.06, rtol=1e-6)
    np.testing.assert_allclose(out["opacities"], 1 / (1 + np.exp(-3.0)), atol=1 / 255)
    colours = np.unique(out["rgb"], axis=0)
    np.testing.assert_allclose(colours, [[0.3, 0.6, 0.3], [0.5, 0.5, 0.45]], atol=0.5 / 255 + 1e-6)
