"""The torch (packed-pairs), numba (compiled tiles) and tiles rasterisers against the brute-force oracle."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from oscd_core.camera import Camera
from oscd_core.gaussians import Gaussians
from oscd_core.render import blend_weights, rasterize
from oscd_core.render.packed import _candidate_pairs
from oscd_core.render.projection import project
from oscd_core.render.reference import rasterize_reference

PARAMS = ["means", "log_scales", "quats", "opacity_logits", "sh"]


def random_scene(n, seed, dtype=torch.float32, degree=2, opaque=False, spread=0.5):
    gen = torch.Generator().manual_seed(seed)
    g = Gaussians.from_points(torch.randn(n, 3, generator=gen) * spread, torch.rand(n, 3, generator=gen),
                              sh_degree=degree)
    g = replace(
        g,
        log_scales=torch.log(torch.rand(n, 3, generator=gen) * 0.15 + 0.03),
        quats=torch.randn(n, 4, generator=gen),
        opacity_logits=(torch.full((n,), 6.0) if opaque else torch.randn(n, generator=gen) * 2),
        sh=torch.randn(g.sh.shape, generator=gen) * 0.3,
    )
    return g._map(lambda x: x.to(dtype) if x.is_floating_point() else x)


def camera(w=32, h=24, eye=(0.1, -0.2, -3.0)):
    return Camera.look_at(eye, [0, 0, 0], [0, -1, 0], 0.9 * w, 0.95 * w, w / 2 + 0.3, h / 2 - 0.2, w, h)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("backend", ["torch", "numba", "tiles"])
def test_forward_matches_brute_force(seed, backend):
    g = random_scene(80, seed)
    cam = camera()
    bg = torch.tensor([0.2, 0.1, 0.4])
    out = rasterize(g, cam, backend=backend, background=bg)
    c, a, d = rasterize_reference(g, cam, background=bg)
    assert out.n_pairs > 500
    assert (out.color - c).abs().max() <= 1e-5
    assert (out.alpha - a).abs().max() <= 1e-5
    assert (out.depth - d).abs().max() <= 1e-5


@pytest.mark.parametrize("backend", ["torch", "numba", "tiles"])
def test_early_termination_is_exact(backend):
    # Stacked, nearly opaque Gaussians: many pixels reach T < 1e-4 and must stop there.
    g = random_scene(150, 7, opaque=True, spread=0.2)
    cam = camera()
    proj = project(g, cam)
    candidates = len(_candidate_pairs(proj, cam.width, cam.height)[0])
    out = rasterize(g, cam, backend=backend)
    c, a, d = rasterize_reference(g, cam)
    assert out.n_pairs < 0.8 * candidates, "scene must exercise early termination"
    assert (out.color - c).abs().max() <= 1e-5
    assert (out.alpha - a).abs().max() <= 1e-5
    assert (1 - out.alpha).min() < 1e-3


@pytest.mark.parametrize("backend", ["torch", "numba", "tiles"])
def test_gradients_match_finite_differences(backend):
    g = random_scene(10, 3, dtype=torch.float64, degree=2)
    cam = camera(16, 12)
    gen = torch.Generator().manual_seed(0)
    wc = torch.randn(12, 16, 3, generator=gen, dtype=torch.float64)
    wa = torch.randn(12, 16, generator=gen, dtype=torch.float64)
    wd = torch.randn(12, 16, generator=gen, dtype=torch.float64)
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)

    def loss(*params):
        o = rasterize(replace(g, **dict(zip(PARAMS, params))), cam, backend=backend, background=bg)
        return (o.color * wc).sum() + (o.alpha * wa).sum() + (o.depth * wd).sum()

    params = [getattr(g, k).clone().requires_grad_(True) for k in PARAMS]
    assert torch.autograd.gradcheck(loss, params, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_means2d_gradient_is_exposed():
    g = random_scene(40, 4)
    g.means.requires_grad_(True)
    out = rasterize(g, camera())
    out.color.sum().backward()
    assert out.means2d.grad is not None
    vis = out.visible
    assert vis.any() and (out.radii[vis] > 0).all() and (out.radii[~vis] == 0).all()
    assert out.means2d.grad[vis].abs().sum() > 0
    assert out.means2d.grad[~vis].abs().sum() == 0


def test_blend_weights_reproduce_render():
    g = random_scene(120, 5, degree=0)
    cam = camera(40, 30)
    out = rasterize(g, cam)
    bw = blend_weights(g, cam)
    center = torch.as_tensor(cam.center, dtype=torch.float32)
    assert len(bw) == out.n_pairs
    assert (bw.render(g.colors(center)) - out.color).abs().max() <= 1e-5
    assert (bw.render(torch.ones(len(g))) - out.alpha).abs().max() <= 1e-5
    csr = bw.to_sparse_csr()
    c = torch.rand(len(g))
    assert ((csr @ c).reshape(30, 40) - bw.render(c)).abs().max() <= 1e-5


def test_override_color_renders_scalar_values():
    g = random_scene(60, 6)
    cam = camera()
    values = torch.rand(len(g))
    out = rasterize(g, cam, override_color=values)
    c, _, _ = rasterize_reference(g, cam, override_color=values)
    assert out.color.shape == (24, 32, 1)
    assert (out.color - c).abs().max() <= 1e-5


def test_behind_camera_is_culled():
    g = random_scene(30, 8)
    cam = camera(eye=(0, 0, -3))
    g.means[:, 2] = -5.0  # everything behind the camera
    out = rasterize(g, cam)
    assert out.n_pairs == 0 and not out.visible.any() and out.alpha.abs().max() == 0


def test_numba_blend_weights_match_torch_backend():
    g = random_scene(150, 9, degree=0)
    cam = camera(40, 30)
    a = blend_weights(g, cam, min_weight=1e-3, backend="torch")
    b = blend_weights(g, cam, min_weight=1e-3, backend="numba")
    assert len(a) > 1000 and len(a) == len(b)
    assert torch.equal(a.pixel, b.pixel) and torch.equal(a.gaussian, b.gaussian)
    assert (a.weight - b.weight).abs().max() <= 1e-6


def test_numba_csr_weights_and_transpose():
    from oscd_core.render.numba_backend import render_with_weights

    g = random_scene(120, 10, degree=0)
    cam = camera(40, 30)
    colors = torch.rand(len(g), 3)
    rgb, csr = render_with_weights(g, cam, colors)
    ref = rasterize(g, cam, backend="torch", override_color=colors)
    assert (rgb - ref.color).abs().max() <= 1e-5
    W = torch.sparse_csr_tensor(torch.from_numpy(csr.crow), torch.from_numpy(csr.col).long(),
                                torch.from_numpy(csr.val), (30 * 40, len(g))).to_dense()
    crow_t, col_t, val_t = csr.transpose()
    WT = torch.sparse_csr_tensor(torch.from_numpy(crow_t), torch.from_numpy(col_t).long(),
                                 torch.from_numpy(val_t), (len(g), 30 * 40)).to_dense()
    assert torch.equal(WT, W.T)
    assert ((W @ colors).reshape(30, 40, 3) - ref.color).abs().max() <= 1e-5


def test_numba_render_stop_keeps_the_weights_and_bounds_the_colour():
    """A pixel that stops once T < min_weight drops only weights below min_weight: W_view is the
    same arrays, the render loses < min_weight × the largest colour, and fewer pairs are composited."""
    from oscd_core.render.numba_backend import _Tiles, render_with_weights
    from oscd_core.render.projection import project

    g = random_scene(400, 12, degree=0, opaque=True, spread=0.3)
    cam = camera(40, 30)
    colors = torch.rand(len(g), 3)
    for min_weight in (1e-3, 3e-3, 1e-2):
        rgb, csr = render_with_weights(g, cam, colors, min_weight)
        rgb_s, csr_s = render_with_weights(g, cam, colors, min_weight, t_stop=min_weight)
        for a, b in ((csr.crow, csr_s.crow), (csr.col, csr_s.col), (csr.val, csr_s.val)):
            assert np.array_equal(a, b), min_weight
        diff = (rgb - rgb_s).abs().max()
        assert 0 < diff < min_weight * colors.max(), min_weight
        assert (rgb_s <= rgb + 1e-7).all()          # only contributions are dropped
    proj = project(g, cam, 0, colors)
    tiles = _Tiles(proj, 40, 30)
    args = (proj.color.float().contiguous().numpy(), proj.depth.float().contiguous().numpy(), 3e-3, True)
    n_full, n_stop = tiles.forward(*args)[6], tiles.forward(*args, 3e-3)[6]
    assert n_stop < 0.9 * n_full


def test_numba_render_is_the_same_on_one_or_two_threads_and_from_two_threads_at_once():
    """One intra-op thread runs the serial twins of the parallel kernels, two run the kernels
    themselves: the same render, weights, Wᵀ and gradients, bit for bit. Two Python threads
    rendering at once (the pipelined loop) take the twins and get the same arrays (the parallel
    kernels launched from two threads at once abort the process in numba's work-queue layer)."""
    import threading

    from oscd_core.render.numba_backend import render_with_weights

    g = random_scene(300, 12, degree=0)
    cam = camera(48, 32)
    colors = torch.rand(len(g), 3)

    def run():
        rgb, csr = render_with_weights(g, cam, colors, 1e-3)
        c = colors.clone().requires_grad_(True)
        out = rasterize(g, cam, backend="numba", override_color=c)
        out.color.square().sum().backward()
        return rgb, (csr.crow, csr.col, csr.val, *csr.transpose()), out.color.detach(), c.grad

    before = torch.get_num_threads()
    got = {}
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            got[n] = run()
    finally:
        torch.set_num_threads(before)
    assert torch.equal(got[1][0], got[2][0])
    for a, b in zip(got[1][1], got[2][1]):
        assert np.array_equal(a, b)
    assert torch.equal(got[1][2], got[2][2]) and torch.equal(got[1][3], got[2][3])
    assert got[1][3].abs().sum() > 0

    results, errors = [[], []], []

    def render_in_thread(i):
        try:
            torch.set_num_threads(1)
            for _ in range(8):     # so that launches of the two threads overlap
                results[i].append(render_with_weights(g, cam, colors, 1e-3))
        except BaseException as exc:   # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=render_in_thread, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for rgb, csr in results[0] + results[1]:
        assert torch.equal(rgb, got[1][0]) and np.array_equal(csr.val, got[1][1][2])


def test_numba_csr_transpose_is_the_same_for_any_number_of_row_blocks():
    from oscd_core.render.numba_backend import _csr_transpose

    rng = np.random.default_rng(3)
    P, N = 700, 260
    dense = (rng.random((P, N)) < 0.04) * rng.random((P, N)).astype(np.float32)
    dense[100:180] = 0.0                                        # empty rows
    dense[:, 50] = 0.0                                          # an empty column
    W = torch.from_numpy(dense.astype(np.float32)).to_sparse_csr()
    crow, col, val = W.crow_indices().numpy(), W.col_indices().numpy().astype(np.int32), W.values().numpy()
    ref = torch.from_numpy(dense.T.copy().astype(np.float32)).to_sparse_csr()
    for blocks in (1, 2, 3, 7):
        crow_t, col_t, val_t = _csr_transpose(crow.astype(np.int64), col, val, N, blocks)
        assert np.array_equal(crow_t, ref.crow_indices().numpy()), blocks
        assert np.array_equal(col_t, ref.col_indices().numpy()), blocks   # rows ascending in every column
        assert np.array_equal(val_t, ref.values().numpy()), blocks


def test_numba_depth_order_is_a_stable_argsort():
    """The radix sort of the depths' float32 bits gives the permutation of a stable sort,
    ties (in index order) included."""
    from oscd_core.render.numba_backend import _depth_order

    rng = np.random.default_rng(5)
    for n in (0, 1, 7, 5000):
        d = rng.uniform(0.01, 40.0, n).astype(np.float32)
        d[: n // 4] = d[n // 2: n // 2 + n // 4]                  # ties
        d[n // 4: n // 3] = np.float32(1e-30) if n else d[:0]    # tiny positive values
        idx = np.sort(rng.choice(10 * n + 1, n, replace=False)).astype(np.int32)
        assert np.array_equal(_depth_order(d.view(np.uint32), idx), idx[np.argsort(d, kind="stable")]), n


@pytest.mark.parametrize("eye", [(0.1, -0.2, -3.0), (0.0, 0.0, -0.4)])
def test_numba_frozen_projection_is_torchs_and_renders_the_same(eye):
    """`project_frozen` gives `project`'s tensors bit for bit (camera close enough that some
    Gaussians are clamped by the Jacobian's limits or behind the near plane), and a render through
    it (cov3d given) is the torch-projected render: the same colours and the same W_view arrays."""
    from oscd_core.render.numba_backend import project_frozen, render_with_weights
    from oscd_core.render.projection import pixel_boxes

    g = random_scene(400, 13, degree=0, spread=0.6)
    cam = camera(40, 30, eye)
    colors = torch.rand(len(g), 3)
    cov3d = g.covariances()
    with torch.no_grad():
        ref = project(g, cam, 0, colors, 0.01, cov3d)
        x0, x1, y0, y1, ok = pixel_boxes(ref, 40, 30)
    got, boxes = project_frozen(g, cam, colors, 0.01, cov3d)
    if eye[2] > -1.0:      # the near camera: Gaussians behind the near plane, and valid ones beyond the clamp
        u = ref.means2d[ref.valid, 0]
        assert (ref.depth <= 0.01).any() and ((u < -0.15 * 40) | (u > 1.15 * 40)).any()
    for name in ("means2d", "depth", "conic", "cov2d", "valid"):
        assert torch.equal(getattr(got, name), getattr(ref, name)), name
    assert 0 < int(ok.sum()) < len(g)
    assert np.array_equal(boxes[4], ok.numpy())
    for a, b in zip((x0, x1, y0, y1), boxes[:4]):      # the boxes' log and sqrt may round apart: ≤ 1 px
        assert np.abs(a.to(torch.int32).numpy()[ok.numpy()] - b[ok.numpy()]).max() <= 1
    for min_weight, t_stop in ((0.0, 0.0), (3e-3, 3e-3)):
        rgb_a, csr_a = render_with_weights(g, cam, colors, min_weight, t_stop=t_stop)
        rgb_b, csr_b = render_with_weights(g, cam, colors, min_weight, t_stop=t_stop, cov3d=cov3d)
        assert torch.equal(rgb_a, rgb_b)
        for a, b in ((csr_a.crow, csr_b.crow), (csr_a.col, csr_b.col), (csr_a.val, csr_b.val)):
            assert np.array_equal(a, b)
