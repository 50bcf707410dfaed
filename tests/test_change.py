"""Online change detection (METHOD.md §3, §4, §7): the sparse fusion path against the
autograd rasteriser, the L_SSF regulariser ablation, cues and their plug-ins, frame
sources, and end to end on a `tiny` synthetic site (reference trained with 3DGS,
frames localised with the pose index): masks beat the pairwise baseline and a
distractor-only round gives near-empty masks."""

from __future__ import annotations

import pickle
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from oscd_core.camera import Camera, Frame
from oscd_core.change import (ChangeConfig, ChangeState, CueConfig, FusionConfig, OnlineDetector, UnreadableFrame,
                              compute_cues, detect_online, frames_from_folder, refine)
from oscd_core.change import fusion
from oscd_core.change.cues import feature_cue, pixel_cue
from oscd_core.change.pipeline import pipelined
from oscd_core.change.representation import value_floor
from oscd_core.gaussians import Gaussians, rgb_to_sh


# ---------------------------------------------------------------------------------------
# a small analytic scene: a textured wall of Gaussians, three cameras, a changed square
# ---------------------------------------------------------------------------------------
W, H = 64, 48


def _wall(n=34, m=26, seed=0) -> Gaussians:
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.linspace(-1.7, 1.7, n), np.linspace(-1.3, 1.3, m))
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 3.0)], 1)
    pts[:, 2] += rng.normal(0, 0.02, len(pts))
    back = pts.copy()
    back[:, 2] += 0.5
    pts = np.concatenate([pts, back]).astype(np.float32)
    g = Gaussians.from_points(pts, rng.random((len(pts), 3)), sh_degree=0, init_opacity=0.8)
    g.log_scales = torch.full_like(g.log_scales, float(np.log(0.06)))
    return g


def _cameras() -> list[Camera]:
    out = []
    for dx in (-0.3, 0.0, 0.25):
        out.append(Camera.look_at([dx, 0.05 * dx, 0.0], [0, 0, 3.0], [0, -1, 0], 60.0, 60.0, W / 2, H / 2, W, H))
    return out


def _square_cue(cam: Camera, seed: int) -> torch.Tensor:
    """C in [0, 2]: 1.7 where the 3D square [-0.5, 0.2]×[-0.4, 0.3] of the wall projects, noise elsewhere."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:H, 0:W] + 0.5
    # back-project pixels to the wall plane z = 3 (camera looks roughly along +z)
    d = np.stack([(xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy, np.ones_like(xs)], -1) @ cam.R
    s = (3.0 - cam.center[2]) / d[..., 2]
    p = cam.center + d * s[..., None]
    inside = (p[..., 0] > -0.5) & (p[..., 0] < 0.2) & (p[..., 1] > -0.4) & (p[..., 1] < 0.3)
    c = rng.uniform(0, 0.5, (H, W))
    c[inside] = 1.7
    return torch.from_numpy(c.astype(np.float32)), inside


@pytest.fixture(scope="module")
def wall_state():
    g = _wall()
    cams = _cameras()
    cues = [_square_cue(c, i) for i, c in enumerate(cams)]
    return g, cams, cues


def _state(g, cams, cues, min_weight=0.0, **kw) -> ChangeState:
    st = ChangeState.create(g, FusionConfig(min_weight=min_weight, **kw))
    for i, (c, (cue, _)) in enumerate(zip(cams, cues)):
        st.views.append(fusion.make_view(st, f"v{i}", c, cue))
    return st


def test_projected_values_let_a_gaussian_below_zero_be_flagged_again(wall_state):
    """c = max(0, x): a Gaussian pushed below 0 (x < 0) gets no gradient again, whatever later
    views say; with `project_values` d is kept where x ≥ 0, so the changed square comes back."""
    g, cams, cues = wall_state
    found = {}
    for project in (False, True):
        st = _state(g, cams, cues, project_values=project)
        st.d.fill_(value_floor(st.config) - 3.0)     # every value well below 0, as after a long push
        for k in range(450):                     # Adam moves d by about lr per step: c climbs 0 → 1.3
            fusion.fusion_step(st, k % len(cams))
        x = st.config.value_offset + st.config.value_scale * st.d
        assert float(x.min()) >= 0.0 or not project
        m = st.masks()
        found[project] = [float((m[f"v{i}"] & inside).sum() / inside.sum()) for i, (_, inside) in enumerate(cues)]
        false = [float((m[f"v{i}"] & ~inside).sum() / (~inside).sum()) for i, (_, inside) in enumerate(cues)]
        assert max(false) < 0.05
    assert max(found[False]) == 0.0            # stuck at 0: nothing is flagged
    assert min(found[True]) > 0.8


def test_a_value_ceiling_lets_a_gaussian_seen_unchanged_again_come_back(wall_state):
    """m is clamped to [0, 1], so c far above 1 adds nothing, but a Gaussian pushed there needs
    as many steps back when later views see it unchanged: with `max_value` 1 the square's
    mask clears after far fewer steps of change-free cues."""
    g, cams, cues = wall_state
    quiet = [torch.zeros_like(c).reshape(-1) for c, _ in cues]
    steps_back = {}
    for ceiling in (None, 1.0):
        st = _state(g, cams, cues, project_values=True, max_value=ceiling)
        st.d.fill_(20.0)                                         # c = 6.1: a long push up
        fusion.fusion_step(st, 0)
        c = st.config.value_offset + st.config.value_scale * st.d
        assert (float(c.max()) <= 1.0 + 1e-5) if ceiling else float(c.max()) > 5.0
        squares = [inside for _, inside in cues]
        for i, v in enumerate(st.views):
            v.cue = quiet[i]
        k = 0
        while any(st.mask(i)[sq].mean() > 0.5 for i, sq in enumerate(squares)) and k < 5000:
            fusion.fusion_step(st, k % len(cams))
            k += 1
        steps_back[ceiling] = k
    assert 0 < steps_back[1.0] < 0.5 * steps_back[None], steps_back
    assert ChangeConfig.preset("cpu").fusion.max_value == 1.0 and ChangeConfig.preset("paper").fusion.max_value is None


def test_compiled_lobe_kernels_match_the_torch_formula():
    from oscd_core.change.lobe import directions, lobe_gradient, lobe_term

    rng = np.random.default_rng(4)
    means = torch.from_numpy(rng.normal(0, 2, (500, 3)).astype(np.float32))
    center = np.array([0.3, -1.0, 4.0])
    coef = torch.from_numpy(rng.normal(0, 1, (500, 3)).astype(np.float32))
    g = torch.from_numpy(rng.normal(0, 1, 500).astype(np.float32))
    dirs = directions(means, center)
    assert torch.allclose(dirs.norm(dim=1), torch.ones(500), atol=1e-6)
    assert torch.allclose(lobe_term(means, center, coef, 0.24), 0.24 * (dirs * coef).sum(1), atol=1e-6)
    ref = torch.cat([g[:, None] * 0.28, g[:, None] * 0.24 * dirs], 1)
    assert torch.allclose(lobe_gradient(means, center, g, 0.28, 0.24), ref, atol=1e-6)
    # differentiable where the coefficients ask for it (the autograd path)
    c = coef.clone().requires_grad_(True)
    lobe_term(means, center, c, 0.24).sum().backward()
    assert torch.allclose(c.grad, 0.24 * dirs, atol=1e-6)


def test_direction_lobe_gradient_matches_autograd(wall_state):
    """With `value_sh_degree` 1 (d of N×4), the sparse path's explicit gradient of every
    coefficient equals autograd's through the rasteriser, clamps at 0 and max_value included."""
    g, cams, cues = wall_state
    st = _state(g, cams, cues, value_sh_degree=1, max_value=1.0)
    assert st.d.shape == (len(g), 4)
    d = torch.from_numpy(np.random.default_rng(2).normal(0, 0.8, (len(g), 4)).astype(np.float32))
    x = fusion.pre_values(d, st.config, st.lobe_at(st.views[0]))
    assert bool((x < 0).any()) and bool((x > 1).any())          # both clamps are exercised
    for i in range(len(cams)):
        ls, gs = fusion.loss_and_grad_sparse(st.views[i], d, st.config, at=st.lobe_at(st.views[i]))
        la, ga = fusion.loss_and_grad_autograd(st, st.views[i], d)
        assert gs.shape == d.shape and ls == pytest.approx(la, abs=1e-6)
        assert float((gs - ga).abs().max()) <= 1e-5
        assert float(ga[:, 1:].abs().max()) > 1e-4               # the lobe gets a real gradient
    # the constant term alone is the view-independent value; without a view, values() gives it
    st.d = d
    assert torch.equal(st.values(), fusion.change_values(d[:, 0], st.config).clamp(max=1.0))
    # a split child copies one value: online densification asks for degree 0, with a clear message
    from oscd_core.errors import InputError

    with pytest.raises(InputError, match="value_sh_degree"):
        ChangeConfig.preset("cpu", {"fusion.split_min_fraction": 0.1})
    assert ChangeConfig.preset("paper").fusion.value_sh_degree == 0


def test_direction_lobe_keeps_a_patch_changed_from_one_view_only():
    """The halo of an added object: the wall behind it is changed from the view the object blocks
    and unchanged from another. One value per Gaussian must split the difference; the lobe
    flags the patch from the first view and leaves it clear from the second."""
    g = _wall(n=40, m=30)
    left = Camera.look_at([-1.2, 0, 0.0], [0, 0, 3.0], [0, -1, 0], 60.0, 60.0, W / 2, H / 2, W, H)
    right = Camera.look_at([1.2, 0, 0.0], [0, 0, 3.0], [0, -1, 0], 60.0, 60.0, W / 2, H / 2, W, H)
    cue_left, inside = _square_cue(left, 0)
    cue_right = torch.from_numpy(np.random.default_rng(1).uniform(0, 0.3, (H, W)).astype(np.float32))
    out = {}
    for degree in (0, 1):
        st = ChangeState.create(g, ChangeConfig.preset("cpu", {"fusion.value_sh_degree": degree}).fusion)
        st.views += [fusion.make_view(st, "left", left, cue_left.reshape(-1)),
                     fusion.make_view(st, "right", right, cue_right.reshape(-1))]
        for k in range(600):
            fusion.fusion_step(st, k % 2)
        seen = (st.views[0].matrices()[0].to_dense()[torch.from_numpy(inside.reshape(-1))] > 0.1).any(0)
        patch = (st.views[1].render(seen.float()) > 0.5).reshape(H, W)   # the left view's patch, seen from the right
        assert int(patch.sum()) > 50
        out[degree] = (float(st.change_map(0)[torch.from_numpy(inside)].mean()), float(st.change_map(1)[patch].mean()))
    (left0, right0), (left1, right1) = out[0], out[1]
    assert left1 > 0.6 and right1 < 0.1, out                            # changed from the left only
    assert right0 > 0.3 and left1 > left0 + 0.1, out                    # the constant value splits the difference


def test_sparse_path_matches_autograd_rasteriser(wall_state):
    g, cams, cues = wall_state
    st = _state(g, cams, cues)
    d = torch.from_numpy(np.random.default_rng(1).normal(0, 0.8, len(g)).astype(np.float32))
    for reg, lam in ((True, 1.0), (False, 1.0), (True, 1.3)):
        st.config.regulariser, st.config.regulariser_weight = reg, lam
        for i in range(len(cams)):
            ls, gs = fusion.loss_and_grad_sparse(st.views[i], d, st.config)
            la, ga = fusion.loss_and_grad_autograd(st, st.views[i], d)
            assert ls == pytest.approx(la, abs=1e-6)
            assert float((gs - ga).abs().max()) <= 1e-5
            assert float(ga.abs().max()) > 1e-4          # a real gradient, not all zeros
    st.config.regulariser, st.config.regulariser_weight = True, 1.0
    # the same optimisation (same sampled views) on both paths gives the same masks
    masks = {}
    for path in ("sparse", "autograd"):
        full = _state(g, cams, cues).views
        s = ChangeState.create(g, FusionConfig(min_weight=0.0))
        for v in full:
            s.views.append(v)
            fusion.fuse_frame(s, 6, path=path)
        masks[path] = np.stack([s.mask(i) for i in range(len(cams))])
    agree = (masks["sparse"] == masks["autograd"]).mean()
    assert agree >= 0.999, agree
    assert masks["sparse"].any()


@pytest.mark.parametrize("settings", [
    {}, {"regulariser": False}, {"regulariser_weight": 1.25}, {"project_values": True, "max_value": 1.0},
    {"value_sh_degree": 1, "project_values": True, "max_value": 1.0}, {"value_sh_degree": 1},
    {"value_sh_degree": 1, "decay_views": 1}, {"decay_views": 2, "decay_power": 1.0},
])
def test_compiled_fusion_step_is_the_torch_step(wall_state, settings):
    """`fusion_step` on the sparse path runs the compiled step (`change.step`); over 60 steps
    from values that exercise both clamps it keeps d, both Adam moments and the loss of the
    torch step (`loss_and_grad_sparse` then `adam_update`) to float32 rounding."""
    from oscd_core.change import step

    g, cams, cues = wall_state
    st = _state(g, cams, cues, **settings)
    st.d = torch.from_numpy(np.random.default_rng(3).normal(0, 1.5, tuple(st.d.shape)).astype(np.float32))
    x = fusion.pre_values(st.d, st.config, st.lobe_at(st.views[0]))
    assert bool((x < 0).any()) and bool((x > 1).any())
    assert step.available(st, st.views[0], None)
    if settings.get("decay_views"):
        assert float(st.step_scale().min()) < 1.0 and st.step_scale().shape == st.d.shape   # step sizes exercised
    fast, ref = st.fork(), st.fork()
    for k in range(60):
        v = ref.views[k % len(cams)]
        lr, gr = fusion.loss_and_grad_sparse(v, ref.d, ref.config, at=ref.lobe_at(v))
        fusion.adam_update(ref, gr)
        lf = fusion.fusion_step(fast, k % len(cams))
        assert lf == pytest.approx(lr, rel=1e-5, abs=1e-7)
    assert fast.step == ref.step == 60
    moved = float((ref.d - st.d).abs().max())
    assert moved > 0.01                                          # the steps did something
    for a, b, rel in ((fast.d, ref.d, 1e-5), (fast.exp_avg, ref.exp_avg, 1e-4), (fast.exp_avg_sq, ref.exp_avg_sq, 1e-4)):
        assert float(b.abs().max()) > 0 and float((a - b).abs().max()) <= rel * float(b.abs().max()), settings
    if settings.get("max_value"):
        assert float(fast.d[..., 0].max() if fast.d.dim() == 2 else fast.d.max()) <= fusion.value_ceiling(fast.config) + 1e-6


def test_step_size_decays_with_the_views_that_see_a_gaussian(wall_state):
    """`fusion.decay_views` K: a Gaussian seen by n views steps min(1, K/n)^p times the constant-lr
    step (n from `view_support`), so those seen by at most K views step as before; a split child
    takes its origin's factor; a pickled state recomputes the factors (they are not stored)."""
    g, cams, cues = wall_state
    plain = _state(g, cams, cues)
    n = plain.view_support().clone()
    assert int(n.max()) == len(cams) >= 3 and int(n.min()) == 0
    k = 2
    for power in (0.5, 1.0):
        st = _state(g, cams, cues, decay_views=k, decay_power=power)
        want = torch.clamp(k / n.clamp_min(1.0), max=1.0) ** power
        assert torch.allclose(st.step_scale(), want) and st.step_scale().shape == st.d.shape
        a, b = plain.fork(), st.fork()
        fusion.fusion_step(a, 0)
        fusion.fusion_step(b, 0)
        da, db = a.d - plain.d, b.d - st.d
        moved = da.abs() > 1e-6
        assert int(moved.sum()) > 100 and bool(((n > k) & moved).any()) and bool(((n <= k) & moved).any())
        assert torch.allclose(db[moved], da[moved] * want[moved], rtol=1e-4, atol=1e-8), power
    st = _state(g, cams, cues, decay_views=k, split_min_fraction=0.2)   # split children: their origin's factor
    most = torch.argsort(n, descending=True)[:2]
    st.ensure_splits().split(most, torch.zeros(2, dtype=torch.int64))
    st.d = torch.cat([st.d, st.d[most]])
    sc = st.step_scale()
    assert sc.shape == st.d.shape and bool((sc[most] < 1).all()) and torch.equal(sc[-2:], sc[most])
    st.config = st.config.model_copy(update={"decay_power": 0.5})   # a new setting, new factors
    assert torch.allclose(st.step_scale()[most], sc[most].sqrt())
    back = pickle.loads(pickle.dumps(st))
    assert "_step_scale" not in back.__dict__ and torch.equal(back.step_scale(), st.step_scale())


def test_online_render_backends_give_the_same_views(wall_state):
    """The numba and torch renders of R_ref give the same view; with `render_stop` (the cpu
    preset) the numba one keeps W_view and its colour moves by less than min_weight."""
    g, cams, _ = wall_state
    cfg = ChangeConfig.preset("cpu", {"fusion.render_stop": False})
    a = OnlineDetector(g, None, cfg.model_copy(update={"render_backend": "numba"}))
    b = OnlineDetector(g, None, cfg.model_copy(update={"render_backend": "torch"}))
    stop = OnlineDetector(g, None, ChangeConfig.preset("cpu"))
    assert stop.config.fusion.render_stop and stop.config.render_backend == "numba"
    n_moved = 0
    for cam in cams:
        (ra, va), (rb, vb) = a.render_reference(cam, 1e-3), b.render_reference(cam, 1e-3)
        assert np.abs(ra - rb).max() <= 1e-5 and va.nnz == vb.nnz > 1000
        for k in ("crow", "col", "crow_t", "col_t"):
            assert torch.equal(getattr(va, k).long(), getattr(vb, k).long()), k
        assert (va.val - vb.val).abs().max() <= 1e-6 and (va.val_t - vb.val_t).abs().max() <= 1e-6
        rs, vs = stop.render_reference(cam, 1e-3)
        for k in ("crow", "col", "val", "crow_t", "col_t", "val_t"):
            assert torch.equal(getattr(vs, k), getattr(va, k)), k
        assert np.abs(rs - ra).max() < 1e-3
        n_moved += int((rs != ra).any())
    assert n_moved > 0        # the stop did drop contributions in this scene


def test_regulariser_prevents_all_changed(wall_state):
    g, cams, cues = wall_state
    covered = np.stack([(v.render(torch.ones(len(g))) > 0.5).reshape(H, W).numpy()
                        for v in _state(g, cams, cues, min_weight=1e-3).views])
    inside = np.stack([c[1] for c in cues])
    out = {}
    for reg in (True, False):
        st = _state(g, cams, cues, min_weight=1e-3, regulariser=reg)
        full = st.views
        st.views = []
        for v in full:
            st.views.append(v)
            fusion.fuse_frame(st, 16)
        fusion.optimise(st, 150)
        out[reg] = np.stack([st.mask(i) for i in range(len(full))])
    # without the regulariser the trivial solution wins: (almost) everything is "changed"
    assert out[False][covered].mean() > 0.95
    # with it: the square, and little else
    m = out[True]
    iou = (m & inside).sum() / (m | inside).sum()
    assert iou > 0.6, iou
    assert m[covered & ~inside].mean() < 0.1


def test_state_pickles_and_continues(wall_state):
    g, cams, cues = wall_state
    st = _state(g, cams, cues, min_weight=1e-3)
    fusion.optimise(st, 10)
    st2 = pickle.loads(pickle.dumps(st))
    fusion.optimise(st, 5)
    fusion.optimise(st2, 5)
    assert torch.equal(st.d, st2.d)
    assert all(np.array_equal(a, b) for a, b in zip(st.masks().values(), st2.masks().values()))


# ---------------------------------------------------------------------------------------
# online densification in weight space (oscd_core.change.densify)
# ---------------------------------------------------------------------------------------
def _coarse_wall():
    """The wall with Gaussians too large for the square's outline (each straddles it)."""
    g = _wall(12, 9)
    g.log_scales = torch.full_like(g.log_scales, float(np.log(0.2)))
    return g


def test_a_split_partitions_the_weights_and_matches_a_dense_reference(wall_state):
    from oscd_core.change.densify import split_step
    from oscd_core.change.representation import change_values, ssf_loss

    _, cams, cues = wall_state
    g = _coarse_wall()
    st = _state(g, cams, cues, split_min_fraction=0.2)
    st.d = torch.from_numpy(np.random.default_rng(2).normal(0, 0.5, len(g)).astype(np.float32))
    before = [st.change_map(i).clone() for i in range(3)]
    alpha = [st.reference_alpha(i).clone() for i in range(3)]
    n = split_step(st, 1)
    assert n > 0 and st.d.numel() == len(g) + n == st.splits.n_total
    for i in range(3):       # children inherit d: nothing moves; every pixel keeps its weight
        assert float((st.change_map(i) - before[i]).abs().max()) <= 1e-6
        assert float((st.reference_alpha(i) - alpha[i]).abs().max()) <= 1e-6
        assert float((st.render(i, torch.ones(st.d.numel())) - alpha[i].reshape(-1)).abs().max()) <= 1e-5
    split_step(st, 0)                                    # a second batch: children split again
    d = torch.from_numpy(np.random.default_rng(1).normal(0, 0.8, st.d.numel()).astype(np.float32))
    for i in range(3):
        v = st.views[i]
        W, _ = v.matrices()
        D, _ = st.split_matrices(i)
        dense = torch.cat([W.to_dense(), torch.zeros(v.n_pixels, st.d.numel() - len(g))], 1) + D.to_dense()
        assert float(dense.min()) >= -1e-6                # shares, not signed corrections, in effect
        children = dense[:, len(g):]
        assert float(children.sum()) > 1.0                # the children carry weight in every view
        ls, gs = fusion.loss_and_grad_sparse(v, d, st.config, st.split_matrices(i))
        dd = d.clone().requires_grad_(True)
        loss = ssf_loss(v.cue, dense @ change_values(dd, st.config))
        loss.backward()
        assert ls == pytest.approx(float(loss.detach()), abs=1e-6)
        assert float((gs - dd.grad).abs().max()) <= 1e-6 and float(dd.grad.abs().max()) > 1e-4
    with pytest.raises(ValueError, match="autograd"):
        fusion.loss_and_grad_autograd(st, st.views[0], st.d)
    st2 = pickle.loads(pickle.dumps(st))                 # the log pickles, the tables are rebuilt
    assert all(np.array_equal(a, b) for a, b in zip(st.masks().values(), st2.masks().values()))
    st.reset()
    assert st.splits is None and st.d.numel() == len(g)


def test_online_densification_sharpens_a_change_that_large_gaussians_straddle(wall_state):
    _, cams, cues = wall_state
    g = _coarse_wall()
    views = _state(g, cams, cues).views
    iou, splits = {}, {}
    for frac in (0.0, 0.2):
        st = ChangeState.create(g, FusionConfig(min_weight=0.0, split_min_fraction=frac))
        for _ in range(3):
            for v in views:
                st.views.append(v)
                fusion.fuse_frame(st, 16)
        ious = []
        for i in range(len(st.views)):
            m, gt = st.mask(i), cues[i % 3][1]
            ious.append((m & gt).sum() / max(1, (m | gt).sum()))
        iou[frac], splits[frac] = float(np.mean(ious)), st.d.numel() - len(g)
    assert splits[0.0] == 0 and splits[0.2] > 0
    assert iou[0.2] >= iou[0.0] + 0.1, iou


def test_fused_cue_mask_rule_averages_the_change_map_with_the_frame_cue(wall_state):
    g, cams, cues = wall_state
    st = _state(g, cams, cues, min_weight=1e-3)
    fusion.optimise(st, 60)
    for i, v in enumerate(st.views):
        m = st.change_map(i).numpy()
        C = v.cue.reshape(H, W).numpy()
        assert np.array_equal(st.mask(i), m > 0.5)                       # the method's rule is the default
        fc = st.mask(i, "fused_cue")
        assert np.array_equal(fc, 0.5 * (m + 0.5 * C) > 0.5)
        assert fc[cues[i][1]].mean() > 0.9 and fc[~cues[i][1]].mean() < 0.05   # the square, little else
    assert all(np.array_equal(a, b) for a, b in zip(st.masks("fused_cue").values(),
                                                     [st.mask(i, "fused_cue") for i in range(len(st.views))]))
    with pytest.raises(ValueError, match="mask rule"):
        st.mask(0, "vote")


def test_online_masks_use_the_online_threshold_and_refined_masks_the_mask_threshold(wall_state):
    from oscd_core.change.online import replay_online

    g, cams, cues = wall_state
    views = _state(g, cams, cues, min_weight=1e-3).views
    assert FusionConfig().online_threshold() == FusionConfig().mask_threshold == 0.5   # the paper: one threshold
    assert ChangeConfig.preset("paper").fusion.online_threshold() == 0.5
    cfg = ChangeConfig.preset("cpu", {"fusion.min_weight": 1e-3, "fusion.online_mask_threshold": 0.3})
    online, _, st = replay_online(g, views, cfg)
    hand = ChangeState.create(g, cfg.fusion)
    for i, v in enumerate(views):                     # each frame's mask when it arrives, at 0.3
        hand.add_view(v)
        fusion.fuse_frame(hand)
        assert np.array_equal(online[v.name], hand.mask(i, threshold=0.3))
        assert not (hand.mask(i) & ~hand.mask(i, threshold=0.3)).any()      # 0.5 flags a subset
    assert sum(m.sum() for m in online.values()) > sum(hand.mask(i).sum() for i in range(len(views)))
    for name, m in st.refined_masks().items():         # after the round: m > 0.5, united with the online masks
        i = st.names.index(name)
        assert np.array_equal(m, st.mask(i) | online[name])


def test_the_fused_map_is_trusted_as_far_as_views_have_seen_its_gaussians(wall_state):
    g, cams, cues = wall_state
    moderate = [(torch.where(c > 1.0, torch.tensor(1.2), c), inside) for c, inside in cues]   # C = 1.2 in the square
    st = _state(g, cams, moderate, min_weight=1e-3, mask_rule="fused_cue", cue_weight=0.75)
    st.d.fill_(-10.0)                                            # c = 0: the fused map says "unchanged" everywhere
    seen = st.view_support().clone()
    assert seen.max() == len(cams) and (seen == 0).any()        # the back layer is hidden from every view
    trusted = np.stack([st.mask(i) for i in range(3)])           # 0.75·C/2 = 0.45 < 0.5: the map wins
    st.config.support_views = 1                                  # every visible Gaussian is seen by ≥ 1 view
    assert np.array_equal(np.stack([st.mask(i) for i in range(3)]), trusted) and not trusted.any()
    st.config.support_views = 1000                               # no view count suffices: the frame's cue decides
    own = np.stack([st.mask(i) for i in range(3)])
    square = np.stack([inside for _, inside in cues])
    assert own[square].mean() > 0.9 and not own[~square].any()
    fork = st.fork()                                            # the counts travel with the state
    assert torch.equal(fork.view_support(), seen)
    st.views.append(st.views[0])                                 # a view appended later is counted once
    once = (torch.mv(st.views[0].matrices()[1], torch.ones(W * H)) >= 1.0).float()
    assert torch.equal(st.view_support(), seen + once)


def test_a_region_no_pixel_of_the_frame_supports_is_not_flagged(wall_state):
    """After refinement a patch of Gaussians can sit at c = 1 on moderate cues alone (their
    mean exceeds L_SSF's balance point): with `support_cue` a mask region is kept only where
    the frame's own cue is strong at some of its pixels."""
    g, cams, cues = wall_state
    x, y = g.means[:, 0], g.means[:, 1]
    patch = (x > 0.45) & (x < 0.85) & (y > -0.4) & (y < -0.05)
    base = {"min_weight": 1e-3, "mask_rule": "fused_cue", "cue_weight": 0.75}
    probe = _state(g, cams, cues, **base)
    probe.d.fill_(-10.0)
    probe.d[patch] = 10.0                                          # c = 1 on the patch, 0 elsewhere
    lit = [probe.change_map(i).numpy() > 0.9 for i in range(len(cams))]
    moderate, half = [], []
    for (cue, inside), p in zip(cues, lit):
        assert p.sum() > 30 and not (p & inside).any()
        c = cue.clone().reshape(H, W)
        c[torch.from_numpy(p)] = 0.8                               # 0.25·1 + 0.375·0.8 > 0.5: flagged by the map
        moderate.append((c.reshape(-1), inside))
        c = c.clone()
        c[torch.from_numpy(p & (np.arange(W)[None, :] % 4 == 0))] = 1.2   # a quarter of its columns strong
        half.append((c.reshape(-1), inside))
    for cue_set, kept in ((moderate, False), (half, True)):
        on = _state(g, cams, cue_set, **base, support_cue=0.9)
        off = _state(g, cams, cue_set, **base)
        for st in (on, off):
            st.d.copy_(probe.d)
        for i in range(len(cams)):
            a, b = on.mask(i), off.mask(i)
            assert b[lit[i]].mean() > 0.9                          # without the rule the patch is flagged
            assert a[lit[i]].mean() > 0.9 if kept else not a[lit[i]].any()
            square = cues[i][1]
            assert a[square].mean() > 0.9 and np.array_equal(a[square], b[square])   # the real change stays
    assert ChangeConfig.preset("cpu").fusion.support_cue == 0.9
    assert ChangeConfig.preset("paper").fusion.support_cue == 0.0


def test_pixels_the_survey_never_saw_are_not_flagged(wall_state):
    """Where R_ref has no surface (alpha below min_reference_alpha) a high cue is not a change:
    the wall's right part is cut away, the cue is high there and on the changed square."""
    g, cams, cues = wall_state
    keep = g.means[:, 0] < 0.6
    hole = g.select(keep)
    probe = _state(hole, cams, cues, min_weight=1e-3)
    bare = [probe.reference_alpha(i).numpy() < 0.2 for i in range(len(cams))]
    high = []
    for (cue, inside), b in zip(cues, bare):
        assert b[:, W - 8:].mean() > 0.9 and 0.1 < b.mean() < 0.5 and not b[inside].any()  # cut away, not the square
        c = cue.clone().reshape(H, W)
        c[torch.from_numpy(b)] = 1.7
        high.append((c.reshape(-1), inside))
    base = {"min_weight": 1e-3, "mask_rule": "fused_cue", "cue_weight": 0.75}
    on = _state(hole, cams, high, **base, min_reference_alpha=0.2)
    off = _state(hole, cams, high, **base)
    for st in (on, off):
        fusion.optimise(st, 60)
    for i in range(len(cams)):
        a, b = on.mask(i), off.mask(i)
        assert not a[bare[i]].any() and b[bare[i]].mean() > 0.9    # flagged only without the rule
        assert np.array_equal(a[~bare[i]], b[~bare[i]])            # nothing else changes
        assert a[cues[i][1]].mean() > 0.9                          # the changed square still is
    assert ChangeConfig.preset("cpu").fusion.min_reference_alpha == 0.2
    assert ChangeConfig.preset("paper").fusion.min_reference_alpha == 0.0


def _guided_reference(guide: np.ndarray, p: np.ndarray, r: int, eps: float) -> np.ndarray:
    """The guided filter written out window by window (borders replicated): a ridge fit of p
    on the guide's colours per window, the fits of the windows that cover a pixel averaged."""
    C, Hh, Ww = guide.shape
    gp = np.pad(guide, ((0, 0), (r, r), (r, r)), mode="edge")
    pp = np.pad(p, r, mode="edge")
    a = np.zeros((C, Hh + 2 * r, Ww + 2 * r))
    b = np.zeros((Hh + 2 * r, Ww + 2 * r))
    for y in range(r, Hh + r):                      # window centres inside the image
        for x in range(r, Ww + r):
            I = gp[:, y - r:y + r + 1, x - r:x + r + 1].reshape(C, -1)
            q = pp[y - r:y + r + 1, x - r:x + r + 1].reshape(-1)
            mi, mq = I.mean(1), q.mean()
            cov = (I - mi[:, None]) @ (I - mi[:, None]).T / I.shape[1]
            ak = np.linalg.solve(cov + eps * np.eye(C), (I - mi[:, None]) @ (q - mq) / I.shape[1])
            a[:, y, x], b[y, x] = ak, mq - ak @ mi
    a = np.pad(a[:, r:Hh + r, r:Ww + r], ((0, 0), (r, r), (r, r)), mode="edge")   # windows past the border
    b = np.pad(b[r:Hh + r, r:Ww + r], r, mode="edge")                              # replicate the last ones
    out = np.zeros((Hh, Ww))
    for y in range(Hh):
        for x in range(Ww):
            ab = a[:, y:y + 2 * r + 1, x:x + 2 * r + 1].reshape(C, -1).mean(1)
            out[y, x] = ab @ guide[:, y, x] + b[y:y + 2 * r + 1, x:x + 2 * r + 1].mean()
    return out


def test_guided_filter_matches_the_filter_written_window_by_window():
    from oscd_core.change.snap import fast_guided_filter, guided_filter

    rng = np.random.default_rng(0)
    guide = rng.random((2, 11, 13))
    p = (rng.random((11, 13)) > 0.6).astype(np.float64)
    p[:, :4] = 0.0                                  # windows with one value only: the skipped solves
    want = _guided_reference(guide, p, 2, 1e-2)
    np.testing.assert_allclose(guided_filter(torch.from_numpy(guide), torch.from_numpy(p), 2, 1e-2).numpy(), want,
                               atol=1e-9)
    np.testing.assert_allclose(fast_guided_filter(guide, p, 2, 1e-2), want, atol=1e-9)
    # the compiled fast filter (shrunk, enlarged back) is the torch one, on sizes the shrinking does not divide
    for C, h, w, r, sub in ((6, 61, 83, 6, 2), (6, 50, 47, 7, 3), (3, 33, 29, 6, 2)):
        g = rng.random((C, h, w))
        p = np.zeros((h, w))
        p[h // 4:h // 2 + 5, w // 3:w // 2 + 7] = 1.0
        want = guided_filter(torch.from_numpy(g), torch.from_numpy(p), r, 1e-4, sub).numpy()
        assert np.abs(want).max() > 0.5
        np.testing.assert_allclose(fast_guided_filter(g, p, r, 1e-4, sub), want, atol=1e-9)


def test_snapped_masks_follow_the_outline_in_the_frame_or_in_the_render():
    """An added square is an edge of the frame, a removed one an edge of the render: a mask 3 px
    too wide (the smooth cue's outline) snaps onto either, one 3 px too narrow grows towards it;
    an empty mask stays empty, and a mask over a guide without edges keeps its place."""
    from oscd_core.change.snap import edge_guide, guided_filter, snap_mask

    rng = np.random.default_rng(1)
    Hh, Ww = 60, 80
    back = np.clip(0.45 + 0.1 * rng.standard_normal((Hh, Ww, 3)), 0, 1).astype(np.float32)   # textured
    square = np.zeros((Hh, Ww), bool)
    square[18:42, 25:55] = True
    with_square = back.copy()
    with_square[square] = (0.85, 0.3, 0.2)
    wide = cv2.dilate(square.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    narrow = cv2.erode(square.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)

    def iou(a, b):
        return (a & b).sum() / (a | b).sum()

    for frame, render in ((with_square, back), (back, with_square)):      # added, removed
        guide = edge_guide(frame, render)
        for sub in (1, 2):
            assert iou(snap_mask(wide, guide, 6, 1e-4, subsample=sub), square) > 0.85 > 0.7 > iou(wide, square)
            assert np.array_equal(snap_mask(wide, guide, 6, 1e-4, subsample=sub),
                                  snap_mask(wide, guide, 6, 1e-4, subsample=sub, compiled=False))
            assert iou(snap_mask(narrow, guide, 6, 1e-4, subsample=sub), square) > iou(narrow, square) + 0.04
        assert not snap_mask(np.zeros((Hh, Ww), bool), guide, 6, 1e-4, subsample=1).any()
        small = np.zeros((Hh, Ww), bool)
        small[20:30, 30:40] = True                   # the bounding box alone is filtered: same result
        whole = guided_filter(guide.reshape(Hh, Ww, 6).permute(2, 0, 1).float() / 255.0,
                              torch.from_numpy(small).float(), 6, 1e-4) > 0.5
        assert np.array_equal(snap_mask(small, guide, 6, 1e-4, subsample=1), whole.numpy())
    flat = edge_guide(np.full((Hh, Ww, 3), 0.5, np.float32), np.full((Hh, Ww, 3), 0.5, np.float32))
    assert iou(snap_mask(wide, flat, 6, 1e-4, subsample=1), wide) > 0.9
    assert ChangeConfig.preset("cpu").fusion.snap_radius == 0.02 == ChangeConfig.preset("gpu").fusion.snap_radius
    assert ChangeConfig.preset("paper").fusion.snap_radius == 0.0


def test_a_view_with_a_guide_gets_its_mask_snapped(wall_state):
    """The frame shows the changed square 2 px smaller than the cue does: with the view's guide,
    its mask moves onto the frame's outline; without one it is as before."""
    from oscd_core.change.snap import snap_mask

    g, cams, cues = wall_state
    st = _state(g, cams, cues, min_weight=1e-3, mask_rule="fused_cue", cue_weight=0.75, snap_radius=0.1)
    fusion.optimise(st, 60)
    plain = st.masks()                               # views without a guide: as before
    rng = np.random.default_rng(2)
    outlines = []
    for v, (_, inside) in zip(st.views, cues):
        outline = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        img = np.repeat(np.where(outline, 0.9, 0.2)[..., None], 3, -1) + 0.02 * rng.standard_normal((H, W, 3))
        v.guide = torch.from_numpy((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)).reshape(-1)
        outlines.append(outline)
    r = round(0.1 * W)
    for i, (v, outline) in enumerate(zip(st.views, outlines)):
        snapped = st.mask(i)
        assert np.array_equal(snapped, snap_mask(plain[v.name], v.guide, r, 1e-4))
        assert (snapped ^ outline).sum() < 0.5 * (plain[v.name] ^ outline).sum()


# ---------------------------------------------------------------------------------------
# cues and plug-ins
# ---------------------------------------------------------------------------------------
def _box(rows: slice, cols: slice, shape=(240, 320)) -> np.ndarray:
    """A bool mask of one rectangle of a frame."""
    m = np.zeros(shape, bool)
    m[rows, cols] = True
    return m


def _soft_shadow(rows: slice, cols: slice, blur: float, shape=(240, 320)) -> np.ndarray:
    """A rectangle's shadow strength in [0, 1] with edges blurred by a Gaussian of `blur` px."""
    return cv2.GaussianBlur(_box(rows, cols, shape).astype(np.float32), (0, 0), blur)


def test_feature_cue_compares_the_frame_relit_so_a_shadow_is_not_new_texture():
    """A soft shadow multiplies the frame by a smooth gain; dense features saw it as change.
    Relit to the render's local brightness (`relit`, the cpu preset's feature cue), the frame's
    features see less of the shadow and as much of a patch of new texture."""
    from oscd_core.change.cues import _to_chw, get_dense_features, relit
    from oscd_core.synthetic.textures import make_texture

    rng = np.random.default_rng(0)
    H, W = 240, 320
    shadow = np.zeros((H, W), np.float32)
    shadow[40:200, 20:150] = 1
    shadow = cv2.GaussianBlur(shadow, (0, 0), 3)
    new = np.zeros((H, W), bool)
    new[80:160, 200:290] = True
    cfg = ChangeConfig.preset("cpu").cues
    assert cfg.feature_relight_sigma > 0 and ChangeConfig.preset("paper").cues.feature_relight_sigma == 0
    ext = get_dense_features(cfg)
    for kind in ("stones", "wood"):
        render = np.ascontiguousarray(make_texture(kind, 320, rng)[:H, :W], dtype=np.float32)
        frame = render * (1 - 0.5 * shadow)[..., None]
        frame[new] = make_texture("books", 320, rng)[:80, :90].reshape(-1, 3)
        f_render = ext(render)
        sigma = cfg.feature_relight_sigma
        lit = relit(_to_chw(frame), _to_chw(render), sigma)[0].permute(1, 2, 0).numpy()
        captured = feature_cue(ext(frame), f_render, H, W, normalise=False).numpy()
        relit_ = feature_cue(ext(np.ascontiguousarray(lit)), f_render, H, W, normalise=False).numpy()
        in_shadow = shadow > 0.5
        assert relit_[in_shadow].mean() < 0.75 * captured[in_shadow].mean(), kind
        assert relit_[new].mean() > 0.9 * captured[new].mean(), kind
        assert relit_[new].mean() > 4 * relit_[in_shadow].mean(), kind
    # the relit frame is the frame times one gain for all channels: its chromaticity is the frame's
    lit_t = relit(_to_chw(frame), _to_chw(render), sigma)[0]
    gain = lit_t / _to_chw(frame)[0].clamp_min(1e-6)
    ok = (_to_chw(frame)[0].min(0).values > 0.05) & (lit_t.max(0).values < 1.0)
    assert float((gain[0] - gain[1])[ok].abs().max()) < 1e-4 and float((gain[0] - gain[2])[ok].abs().max()) < 1e-4


def test_texture_gate_damps_the_features_in_a_deep_shadow_only():
    """`cues.feature_texture_gate` with `feature_gate_max_ratio`: where the frame is much darker
    than the render but keeps its texture (a cast shadow: C_pix low), C_feat is scaled by
    C_pix / gate; a patch of new texture keeps its C_feat, and so does a region brightened with
    its texture kept (not darker: the gate does not apply there). Stones at the time of writing:
    C_pix 0.29 in the shadow, 0.66 on the patch; C_feat in the shadow 0.19 → 0.11 with the gate."""
    from oscd_core.change.cues import get_dense_features
    from oscd_core.synthetic.textures import make_texture

    rng = np.random.default_rng(0)
    H, W = 240, 320
    cfg = ChangeConfig.preset("cpu").cues.model_copy(update={"feature_guide_radius": 0})
    assert cfg.feature_texture_gate == 0.0 and ChangeConfig.preset("paper").cues.feature_texture_gate == 0.0
    gated = cfg.model_copy(update={"feature_texture_gate": 0.5, "feature_gate_max_ratio": 0.6})
    ext = get_dense_features(cfg)
    shadow = _soft_shadow(slice(30, 130), slice(20, 150), 1.0)
    in_shadow, bright = _box(slice(45, 115), slice(35, 135)), _box(slice(150, 220), slice(30, 140))
    new = _box(slice(80, 160), slice(200, 290))
    for kind in ("stones", "wood"):
        render = np.ascontiguousarray(make_texture(kind, 320, rng)[:H, :W], dtype=np.float32) * 0.6
        frame = render * (1 - 0.65 * shadow)[..., None]
        frame[bright] = np.clip(frame[bright] * 1.5, 0, 1)
        frame[new] = make_texture("books", 320, rng)[:80, :90].reshape(-1, 3)
        off, on = compute_cues(frame, render, cfg, ext), compute_cues(frame, render, gated, ext)
        mean = lambda m, r: float(m.numpy()[r].mean())   # noqa: E731
        assert mean(off.pixel, in_shadow) < 0.5 * mean(off.pixel, new), kind   # the shadow keeps the texture
        assert mean(on.feature, in_shadow) < 0.7 * mean(off.feature, in_shadow), kind
        assert mean(on.feature, new) > 0.9 * mean(off.feature, new), kind
        assert torch.equal(on.feature[torch.from_numpy(bright)], off.feature[torch.from_numpy(bright)]), kind
        assert torch.equal(on.pixel, off.pixel), kind


def test_feature_cue_refitted_to_the_edges_stops_at_the_object_and_keeps_it():
    """XFeat's cue is at a quarter of the frame's resolution, so it spills past a changed object onto
    the ground beside it. Refitted to the edges of the frame and the render (`edge_aware`, the cpu
    preset's C_feat), the ring beside a patch of new texture loses several times more of it than the
    patch does (measured on stones, wood, noise and tiles: the ring 10–12 %, the patch 1–3 %)."""
    from oscd_core.change.cues import _to_chw, compute_cues, edge_aware, get_dense_features
    from oscd_core.synthetic.textures import make_texture

    rng = np.random.default_rng(0)
    H, W = 240, 320
    cfg = ChangeConfig.preset("cpu").cues
    assert cfg.feature_guide_radius > 0 and ChangeConfig.preset("paper").cues.feature_guide_radius == 0
    new = np.zeros((H, W), bool)
    new[80:160, 120:210] = True
    near = cv2.dilate(new.astype(np.uint8), np.ones((25, 25), np.uint8)).astype(bool) & ~new
    ext = get_dense_features(cfg)
    for kind in ("stones", "wood", "tiles"):
        render = np.ascontiguousarray(make_texture(kind, 320, rng)[:H, :W], dtype=np.float32)
        frame = render.copy()
        frame[new] = make_texture("books", 320, rng)[:80, :90].reshape(-1, 3)
        coarse = feature_cue(ext(frame), ext(render), H, W, floor=cfg.feature_range_floor())
        fitted = edge_aware(coarse, _to_chw(frame), _to_chw(render), cfg.feature_guide_radius,
                            cfg.feature_guide_eps, cfg.feature_guide_subsample).numpy()
        coarse = coarse.numpy()
        ring = 1 - fitted[near].mean() / coarse[near].mean()
        patch = 1 - fitted[new].mean() / coarse[new].mean()
        assert ring > 0.07 and patch < 0.04 and ring > 3 * patch, (kind, ring, patch)
        assert 0.0 <= fitted.min() and fitted.max() <= 1.0
        # the cpu preset's C_feat is the refit of the same cue without it; C is formed from the refit
        c = compute_cues(frame, render, cfg, ext)
        off = compute_cues(frame, render, cfg.model_copy(update={"feature_guide_radius": 0}), ext)
        refit = edge_aware(off.feature, _to_chw(frame), _to_chw(render), cfg.feature_guide_radius,
                           cfg.feature_guide_eps, cfg.feature_guide_subsample)
        assert torch.allclose(c.feature, refit) and torch.allclose(c.pixel, off.pixel)
        assert torch.allclose(c.combined, c.pixel + cfg.feature_weight * torch.maximum(c.feature, c.colour))


def test_colour_cue_lifts_a_repaint_that_keeps_the_brightness_but_not_a_shadow():
    """A repaint by per-channel gains of mean 1 keeps the luminance, so the dense features (of the
    relit frame) do not see it and C = C_pix + C_feat stays near 1, the masks' C/2 = 0.5. The colour
    cue C_col joins C_feat as max(C_feat, C_col) and lifts it; a grey shadow keeps the chromaticity."""
    from oscd_core.change.cues import get_dense_features
    from oscd_core.synthetic.textures import make_texture

    rng = np.random.default_rng(0)
    H, W = 240, 320
    cfg = ChangeConfig.preset("cpu").cues
    assert cfg.colour_floor > 0 and ChangeConfig.preset("paper").cues.colour_floor == 0
    ext = get_dense_features(cfg)
    shadow = _soft_shadow(slice(40, 200), slice(20, 140), 3)
    paint, inner = _box(slice(80, 160), slice(190, 290)), _box(slice(90, 150), slice(200, 280))
    gains = np.array([0.78, 1.44, 0.59], np.float32)
    gains /= gains.mean()
    for kind in ("stones", "wood"):
        render = np.ascontiguousarray(make_texture(kind, 320, rng)[:H, :W], dtype=np.float32)
        frame = render * (1 - 0.5 * shadow)[..., None]
        frame[paint] = np.clip(frame[paint] * gains, 0, 1)
        c = compute_cues(frame, render, cfg, ext)
        off = compute_cues(frame, render, cfg.model_copy(update={"colour_floor": 0.0}), ext)
        mean = lambda m, r: float(m.numpy()[r].mean())
        assert mean(c.feature, inner) < 0.2, kind                      # the features miss the repaint
        assert mean(c.colour, inner) > 0.5 and mean(c.combined, inner) > 1.4, kind
        assert mean(off.combined, inner) < 1.1, kind                   # without C_col: C/2 at about 0.5
        assert mean(c.colour, shadow > 0.5) < 0.2 and mean(c.combined, shadow > 0.5) < 0.5, kind
        assert off.colour is None and torch.equal(off.combined, off.pixel + off.feature)
        assert torch.equal(c.pixel, off.pixel) and torch.equal(c.feature, off.feature)
        assert torch.equal(c.combined, c.pixel + torch.maximum(c.feature, c.colour))


def test_colour_cues_on_the_renders_white_balance_see_a_subtle_repaint_and_not_the_rounds_white_balance():
    """A round's white balance multiplies each channel by its own gain, so as captured every pixel's
    chromaticity moves, and a repaint whose tint partly undoes it hides. Taken to the render's
    balance first (`colour_match` 'gain': the median of render / frame per channel, which a repaint
    of a quarter of the frame does not move), only the repainted object's chromaticity differs."""
    from oscd_core.change.cues import NoFeatures, _to_chw, matched_gains
    from oscd_core.synthetic.textures import make_texture

    rng = np.random.default_rng(0)
    H, W = 240, 320
    paint, inner, far = _box(slice(60, 180), slice(40, 200)), _box(slice(70, 170), slice(50, 190)), \
        _box(slice(0, 240), slice(240, 320))
    assert ChangeConfig.preset("paper").cues.colour_match == "none"
    for kind in ("stones", "wood"):
        render = np.ascontiguousarray(make_texture(kind, 320, rng)[:H, :W], dtype=np.float32) * 0.8 + 0.1
        frame = render * np.array([1.1, 1.0, 0.88], np.float32)
        frame[paint] *= np.array([0.8, 0.86, 1.0], np.float32)
        frame = np.clip(frame, 0, 1)
        matched = matched_gains(_to_chw(frame), _to_chw(render))[0].permute(1, 2, 0).numpy()
        assert np.abs(matched - render)[far].max() < 1e-4, kind
        cues = {}
        for mode in ("none", "gain"):
            cfg = ChangeConfig.preset("cpu", {"cues.colour_match": mode, "cues.feature": "none",
                                              "cues.colour_floor": 0.2}).cues
            cues[mode] = compute_cues(frame, render, cfg, NoFeatures())
        mean = lambda c, r: float(c.numpy()[r].mean())   # noqa: E731
        assert mean(cues["none"].combined, far) > 0.5 and mean(cues["none"].colour, inner) < 0.05, kind
        assert mean(cues["gain"].combined, far) < 0.01 and mean(cues["gain"].colour, far) < 0.01, kind
        assert mean(cues["gain"].colour, inner) > 0.3 and mean(cues["gain"].combined, inner) > 0.8, kind


@pytest.mark.parametrize("shape, window, sigma", [((1, 15, 240, 320), 11, 1.5), ((1, 2, 60, 80), 49, 8.0),
                                                   ((1, 1, 4, 13), 11, 1.5), ((1, 3, 31, 17), 7, 0.8)])
def test_cue_blur_matches_kornia(shape, window, sigma):
    """The cues' Gaussian window (OpenCV, plane by plane) is kornia's reflect-border blur."""
    import kornia

    from oscd_core.change.cues import _blur

    x = torch.rand(shape, generator=torch.Generator().manual_seed(window))
    if min(shape[-2:]) > window // 2:             # kornia's reflect padding needs pad < size
        ref = kornia.filters.gaussian_blur2d(x, (window, window), (sigma, sigma), border_type="reflect")
        assert (_blur(x, window, sigma) - ref).abs().max() <= 2e-6
    else:                                         # smaller images: a flat one stays flat
        assert torch.allclose(_blur(torch.full(shape, 0.3), window, sigma), torch.tensor(0.3), atol=1e-6)


def test_cues_normalised_and_localised():
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.random((96, 128, 3)).astype(np.float32), (0, 0), 2)
    b = a.copy()
    b[30:60, 40:80] = 1.0 - b[30:60, 40:80]
    # min–max normalised (C_feat before its refit to the images' edges, which keeps it in [0, 1])
    c = compute_cues(b, a, CueConfig(feature="xfeat", device="cpu", feature_guide_radius=0), keep_ssim=True)
    for m in (c.pixel, c.feature):
        assert m.shape == (96, 128) and float(m.min()) == pytest.approx(0, abs=1e-6) and float(m.max()) <= 1.0
    refit = compute_cues(b, a, CueConfig(feature="xfeat", device="cpu")).feature
    assert refit.shape == (96, 128) and float(refit.min()) >= 0.0 and float(refit.max()) <= 1.0
    assert float(c.combined.max()) <= 2.0 + 1e-6
    inside = torch.zeros(96, 128, dtype=torch.bool)
    inside[30:60, 40:80] = True
    for m in (c.pixel, c.feature, refit):
        assert float(m[inside].mean()) > 3 * float(m[~inside].mean())
    assert float(c.ssim[inside].mean()) < float(c.ssim[~inside].mean())
    # the raw pixel cue of identical images is zero
    assert float(pixel_cue(a, a, normalise=False).abs().max()) < 1e-4
    # feature cue: grid difference upsampled and normalised on its own
    fa = torch.zeros(6, 8, 4)
    fb = fa.clone()
    fb[2:4, 3:5] = 1.0
    fc = feature_cue(fa, fb, 48, 64)
    assert fc.shape == (48, 64) and float(fc.max()) == pytest.approx(1.0, abs=1e-6) and float(fc[0, 0]) == 0.0


def test_invariant_pixel_cues_ignore_a_shadow_but_not_an_edit():
    rng = np.random.default_rng(1)
    ref = cv2.GaussianBlur(rng.random((96, 128, 3)).astype(np.float32), (0, 0), 1.5)
    shadow = ref.copy()
    shadow[:, 64:] *= 0.5                       # a cast shadow / exposure drop over half the view
    edit = ref.copy()
    edit[30:60, 20:50] = ref[::-1, ::-1][30:60, 20:50]   # new texture in one region
    inside = np.zeros((96, 128), bool)
    inside[30:60, 20:50] = True
    far = np.ones((96, 128), bool)
    far[:, 56:72] = False                       # away from the shadow boundary
    kinds = ("texture", "structure", "invariant", "l1_dssim")
    raw = {k: pixel_cue(shadow, ref, CueConfig(pixel_cue=k), normalise=False).numpy() for k in kinds}
    assert raw["structure"][far].mean() < 0.02            # a local gain leaves the structure term at 1
    assert raw["invariant"][far].mean() < 0.05            # ... and the chromaticity
    assert raw["texture"][far].mean() < 0.05              # ... and the log-ratio is flat
    assert raw["l1_dssim"][far & (np.arange(128) >= 64)].mean() > 0.1   # the paper's cue fires on it
    # at the shadow's edge the structure term fires; the log-ratio is a clean step there, which the
    # median keeps, so the texture cue stays far below its response to a real edit
    edge = ~far
    raw_edit = pixel_cue(edit, ref, CueConfig(pixel_cue="texture"), normalise=False).numpy()
    assert raw["structure"][edge].mean() > 5 * raw["structure"][far].mean()
    assert raw["texture"][edge].mean() < 0.2 * raw_edit[inside].mean()
    assert raw["texture"][edge].mean() < 0.5 * raw["structure"][edge].mean()
    for kind in ("texture", "structure", "invariant"):
        s_edit = pixel_cue(edit, ref, CueConfig(pixel_cue=kind)).numpy()
        assert s_edit[inside].mean() > 5 * s_edit[~inside].mean()
    # a repaint of a flat surface: no structure to compare, the chromaticity term sees it
    flat = np.full((96, 128, 3), 0.5, np.float32)
    paint = flat.copy()
    paint[30:60, 20:50] = (0.7, 0.4, 0.3)
    for kind in ("invariant", "texture"):
        inv = pixel_cue(paint, flat, CueConfig(pixel_cue=kind), normalise=False).numpy()
        assert inv[35:55, 25:45].mean() > 10 * max(inv[~inside].mean(), 1e-3)


def test_pixel_cue_normalisation_is_robust_to_a_few_extreme_pixels():
    from oscd_core.change.cues import minmax, robust_minmax

    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.random((60, 80)).astype(np.float32))
    x[0, :5] = 50.0                               # five hot pixels
    plain, robust = minmax(x), robust_minmax(x, 0.98)
    assert float(plain[1:].max()) < 0.03           # min–max: the hot pixels squash the rest
    assert float(robust.min()) == 0.0 and float(robust.max()) == 1.0
    assert float((robust >= 1.0).float().mean()) == pytest.approx(0.02, abs=0.002)
    assert float(robust[1:].mean()) == pytest.approx(0.51, abs=0.03)
    assert torch.equal(robust_minmax(x, 1.0), plain)
    # a floor on the range: a map of small values stays small instead of being stretched to [0, 1]
    small = x[1:] * 0.1
    assert float(robust_minmax(small, 1.0, floor=1.0).max()) == pytest.approx(0.1, abs=1e-3)
    fa = torch.zeros(6, 8, 4)
    fb = fa.clone()
    fb[2:4, 3:5] = 0.5                               # raw difference 2 in a few cells
    assert float(feature_cue(fa, fb, 48, 64).max()) == pytest.approx(1.0, abs=1e-6)
    assert float(feature_cue(fa, fb, 48, 64, floor=8.0).max()) == pytest.approx(0.25, abs=1e-3)
    # the defaults: the texture cue set has both floors, the paper's cues none
    assert CueConfig().pixel_normaliser() == (0.98, 0.3) and CueConfig().feature_range_floor() == 7.0
    paper = ChangeConfig.preset("paper").cues
    assert paper.pixel_normaliser() == (1.0, 0.0) and paper.feature_range_floor() == 0.0


def test_sam2_plugin_plumbing_with_a_tiny_random_model():
    pytest.importorskip("transformers")
    from transformers import Sam2Config, Sam2HieraDetConfig, Sam2Model, Sam2VisionConfig

    from oscd_core.change.cues import Sam2Dense

    bb = Sam2HieraDetConfig(hidden_size=8, num_attention_heads=1, image_size=[128, 128], blocks_per_stage=[1, 1, 2, 1],
                            embed_dim_per_stage=[8, 16, 32, 64], num_attention_heads_per_stage=[1, 1, 1, 1],
                            window_size_per_stage=[4, 4, 4, 4], global_attention_blocks=[3],
                            window_positional_embedding_background_size=[4, 4])
    vc = Sam2VisionConfig(backbone_config=bb, backbone_channel_list=[64, 32, 16, 8],
                          backbone_feature_sizes=[[32, 32], [16, 16], [8, 8]])
    torch.manual_seed(0)
    model = Sam2Model(Sam2Config(vision_config=vc))
    ext = Sam2Dense(CueConfig(feature="sam2", sam2_input_size=128, device="cpu"), model=model)
    img = np.random.default_rng(0).random((60, 100, 3)).astype(np.float32)
    f = ext(img)
    assert f.shape == (8, 8, 256) and torch.isfinite(f).all()
    assert ext.valid_fraction(100, 60) == (1.0, pytest.approx(77 / 128))   # aspect kept, padded below
    c = compute_cues(img, img[::-1].copy(), CueConfig(feature="sam2", feature_floor=0.0, feature_guide_radius=0,
                                                      device="cpu"), features=ext)
    assert c.feature.shape == (60, 100) and float(c.feature.max()) == pytest.approx(1.0, abs=1e-5)


def test_sam2_without_weights_is_a_clear_error(tmp_path):
    pytest.importorskip("transformers")
    from oscd_core.change.cues import Sam2Dense
    from oscd_core.errors import InputError

    with pytest.raises(InputError, match="not available locally"):
        Sam2Dense(CueConfig(feature="sam2", sam2_model=str(tmp_path / "nothing"), device="cpu"))


# ---------------------------------------------------------------------------------------
# frame sources and robustness
# ---------------------------------------------------------------------------------------
def test_frames_from_folder_being_filled(tmp_path):
    cam = Camera(50.0, 50.0, 16.0, 12.0, 32, 24)
    folder = tmp_path / "frames"
    folder.mkdir()
    img = (np.random.default_rng(0).random((24, 32, 3)) * 255).astype(np.uint8)

    def writer():
        for i in range(3):
            time.sleep(0.15)
            cv2.imwrite(str(folder / f"f{i}.png"), img)
        (folder / "f3.png").write_bytes(b"not an image")
        time.sleep(0.3)
        (folder / "DONE").touch()

    th = threading.Thread(target=writer)
    th.start()
    got = list(frames_from_folder(folder, cam, watch=True, timeout=10, poll_s=0.05))
    th.join()
    assert [f.name for f in got] == ["f0", "f1", "f2", "f3"]
    assert all(isinstance(f, Frame) and f.image.shape == (24, 32, 3) for f in got[:3])
    assert isinstance(got[3], UnreadableFrame) and got[3].image is None


def test_frames_from_folder_only_some_frames(tmp_path):
    """`only`: the named frames, in name order; a watched folder ends when they are in."""
    cam = Camera(50.0, 50.0, 16.0, 12.0, 32, 24)
    img = (np.random.default_rng(0).random((24, 32, 3)) * 255).astype(np.uint8)
    for i in range(5):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), img)
    assert [f.name for f in frames_from_folder(tmp_path, cam, only={"f3", "f1"})] == ["f1", "f3"]
    (tmp_path / "DONE").touch()
    got = list(frames_from_folder(tmp_path, cam, watch=True, timeout=5, poll_s=0.05, only=["f4"]))
    assert [f.name for f in got] == ["f4"]


def test_unreadable_and_unlocalised_frames_are_reported_not_fatal(wall_state):
    g, cams, _ = wall_state

    class NeverLocalises:
        def localise(self, image, camera):
            from oscd_core.pose import PoseResult

            return PoseResult("unlocalised", "test: no matches", timings_ms={"descriptors": 1.0})

    cfg = ChangeConfig.preset("cpu").model_copy(update={"cues": CueConfig(feature="none")})
    det = OnlineDetector(g, None, cfg, localiser=NeverLocalises())
    img = np.zeros((H, W, 3), np.float32)
    frames = [UnreadableFrame("bad", cams[0], "corrupt"), Frame(img, cams[0], "lost"), Frame(img, cams[1], "known")]
    res = list(detect_online(g, None, frames, cfg, detector=det, poses={"known": cams[1]}, progress=False))
    assert [r.status for r in res] == ["unreadable", "unlocalised", "ok"]
    assert res[0].mask is None and res[1].mask is None and res[2].mask.shape == (H, W)
    assert set(res[2].timings_ms) >= {"render", "cues", "fusion", "mask"}
    assert set(det.refine(5)) == {"known"}


# ---------------------------------------------------------------------------------------
# end to end on a tiny synthetic site: trained reference, localised frames
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def tiny_sites(tmp_path_factory):
    """The `tiny` site and a round of the same site with only distractors (light moved,
    exposure/white balance/gamma, noise); the reference (3DGS trained on the GT
    reference poses + pose index) is built once, in a tmp dir, and serves both."""
    from oscd_core.change import SceneLayout
    from oscd_core.recon.reference import build_reference
    from oscd_core.pose import PoseConfig
    from oscd_core.recon.train import TrainConfig
    from oscd_core.synthetic import cached_site, get_preset

    # seed 1: its changes are visible at 160×120 (seed 0's one change is a subtle retexture
    # that no method separates there: F1 ≈ 0.25 for the online masks and every baseline)
    site = cached_site("tiny", 1)
    base = get_preset("tiny")
    dcfg = base.model_copy(update={"name": "tiny_indoor_ff_distractors_only",
                                   "changes": base.changes.model_copy(update={"n_changes": (0, 0)})})
    dis = cached_site(dcfg, 1)
    ref_a = (site / "reference_scene" / "images" / "ref_0000.png").read_bytes()
    assert ref_a == (dis / "reference_scene" / "images" / "ref_0000.png").read_bytes()  # same reference capture
    # 500 iterations (300 until session 31): at 300 the reference blurred the textured objects, and
    # that blur, not the distractors, made most of the distractor round's flags (refined 2.18 % on
    # an AVX-512 machine against 1.99 % on CI's, bound 2 %); at 500, 1.71 % there, change round F1
    # online / refined / pairwise 0.599 / 0.600 / 0.466 (0.569 / 0.569 / 0.430 at 300)
    tc = TrainConfig.preset("test", iterations=500, max_side=160, holdout_every=0, init_scale=0.5)
    lay = SceneLayout.from_dir(site)
    ref, index = build_reference(lay.reference_images, tmp_path_factory.mktemp("tiny_reference"), lay.reference_model,
                                 train=tc, pose=PoseConfig.preset("cpu"), progress=False)
    return site, dis, ref, index


def _run_round(site, ref, index, cfg):
    from oscd_core.change import SceneLayout, inference_camera
    from oscd_core.io import load_gt_masks

    lay = SceneLayout.from_dir(site)
    det = OnlineDetector(ref, index, cfg, keep_views=True)
    frames = frames_from_folder(lay.inference_images, inference_camera(lay, ref.cameras))
    res = list(detect_online(ref, index, frames, cfg, detector=det, progress=False))
    return det, res, load_gt_masks(lay.gt_masks)


@pytest.mark.slow
def test_end_to_end_tiny_site_beats_pairwise(tiny_sites):
    from oscd_core.change.baselines import pairwise_masks
    from oscd_core.metrics import evaluate_masks

    site, _, ref, index = tiny_sites
    cfg = ChangeConfig.preset("cpu")
    det, res, gt = _run_round(site, ref, index, cfg)
    assert sum(r.ok for r in res) >= len(res) - 1, [r.reason for r in res]
    assert all(r.ok == (r.mask is not None) for r in res)
    online = evaluate_masks({r.name: r.mask for r in res}, gt)
    pairwise = evaluate_masks(pairwise_masks(det.cues, cfg.baselines), gt)
    refined = evaluate_masks(det.refine(800), gt)
    assert online["f1"] > pairwise["f1"], (online["f1"], pairwise["f1"])
    assert refined["f1"] > pairwise["f1"], (refined["f1"], pairwise["f1"])
    # the other two baselines run on the same poses and cues and give a mask per localised frame
    from oscd_core.change.baselines import mv3dcd_masks, nearest_masks

    ok = {r.name: r.camera for r in res if r.ok}
    mv = mv3dcd_masks(det.gaussians, det.state.views, det.cues, cfg, images=det.images, renders=det.renders)
    near = nearest_masks(det.images, ok, ref.cameras, ref.images, cfg)
    for masks in (mv, near):
        assert set(masks) == set(ok) and all(m.shape == gt[n].shape and m.dtype == bool for n, m in masks.items())
        assert 0 <= evaluate_masks(masks, gt)["f1"] <= 1
    pytest.tiny_changed_fraction = float(np.mean([m.mean() for m in det.masks().values()]))


@pytest.mark.slow
def test_pipelined_loop_on_the_tiny_site_gives_the_sequential_masks(tiny_sites):
    """Localised with the pose index, XFeat cues: the pipelined loop (the default) and the
    sequential one give the same results, masks bit for bit."""
    site, _, ref, index = tiny_sites
    _, pipe, _ = _run_round(site, ref, index, ChangeConfig.preset("cpu"))
    _, seq, _ = _run_round(site, ref, index, ChangeConfig.preset("cpu", {"loop.sequential": True}))
    assert sum(r.ok for r in seq) >= len(seq) - 1
    _compare_results(seq, pipe)
    assert [r.camera.to_dict() if r.camera else None for r in seq] == [r.camera.to_dict() if r.camera else None
                                                                       for r in pipe]


@pytest.fixture(scope="module")
def distractor_round(tiny_sites):
    """The distractor-only round of the tiny site, online, then refined (the preset's budget)."""
    site, dis, ref, index = tiny_sites
    det, res, gt = _run_round(dis, ref, index, ChangeConfig.preset("cpu"))
    assert not any(m.any() for m in gt.values())
    ok = [r for r in res if r.ok]
    assert len(ok) >= len(res) - 1
    from oscd_core.change.baselines import pairwise_masks

    from oscd_core.change.online import replay_online

    pairwise = float(np.mean([m.mean() for m in pairwise_masks(det.cues).values()]))
    online = float(np.mean([r.mask.mean() for r in ok]))
    fused_only, _, _ = replay_online(det.gaussians, det.state.views, det.config, rule="fused")
    fused_only = float(np.mean([m.mean() for m in fused_only.values()]))
    refined = float(np.mean([m.mean() for m in det.refine().values()]))
    return online, refined, pairwise, fused_only


@pytest.mark.slow
def test_distractor_only_round_gives_near_empty_online_masks(distractor_round):
    # the fused map alone: measured 0.7 % on tiny seed 1 (pairwise 3.5 %); the default masks blend
    # in the frame's own cue (cue_weight 0.75, chosen on the dev and real suites): 1.86 % here against
    # pairwise 2.53 % (0.73×). Pairwise thresholds the same cue, and C_feat's refit to the images'
    # edges lowered it more (2.83 → 2.53 %) than the fused masks (1.91 → 1.86 %; session 29). The
    # tiny reference is trained afresh, and its float rounding follows the CPU: on session 31's
    # machine (AVX-512) 2.14 % against 2.86 % (0.75×) at 300 iterations, 1.67 % against 2.16 %
    # (0.77×) at the fixture's 500, so the bound leaves room above both machines. With the chromaticity
    # on the render's white balance and colour floor 0.3 (session 38): 1.65 % against 2.20 % (0.75×)
    online, _, pairwise, fused_only = distractor_round
    assert fused_only < 0.01, fused_only
    assert online < 0.8 * pairwise, (online, pairwise)


@pytest.mark.slow
def test_distractor_only_round_stays_near_empty_after_refinement(distractor_round):
    # 800 steps with the paper's rule flagged 2.9 % here (a moved light's shadow on the tiny
    # reference); a budget per view and the frame's own cue in the mask keep it below 2 % (session 38:
    # 1.69 %; colour floor 0.2 instead of 0.3 gave 2.20 %)
    _, refined, _, _ = distractor_round
    assert refined < 0.02, refined


def test_refine_is_a_fixed_number_of_extra_steps_and_offline_mode(wall_state):
    from oscd_core.change import detect_offline

    g, cams, _ = wall_state
    cfg = ChangeConfig.preset("cpu", {"cues.feature": "none", "fusion.n_iter": 3})
    rng = np.random.default_rng(0)
    frames = [Frame(rng.random((H, W, 3)).astype(np.float32), c, f"f{i}") for i, c in enumerate(cams)]
    poses = {f.name: c for f, c in zip(frames, cams)}
    det = OnlineDetector(g, None, cfg)
    list(detect_online(g, None, frames, cfg, detector=det, poses=poses, progress=False))
    assert det.state.step == 3 * len(frames)
    masks = det.refine(7)
    assert det.state.step == 3 * len(frames) + 7 and set(masks) == {"f0", "f1", "f2"}
    offline = ChangeConfig.preset("cpu", {"cues.feature": "none", "fusion.n_iter": 3, "fusion.offline_steps": 11})
    res, off = detect_offline(g, None, frames, offline, poses=poses)
    assert [r.status for r in res] == ["ok"] * 3 and all(r.mask is None for r in res)
    assert set(off) == {"f0", "f1", "f2"} and all(m.shape == (H, W) for m in off.values())


def test_detector_keeps_frame_images_and_renders_only_when_asked(wall_state):
    """The state holds what refinement needs; images, renders and cue maps only with keep_views."""
    g, cams, _ = wall_state
    cfg = ChangeConfig.preset("cpu", {"cues.feature": "none", "fusion.n_iter": 1})
    rng = np.random.default_rng(0)
    frames = [Frame(rng.random((H, W, 3)).astype(np.float32), c, f"f{i}") for i, c in enumerate(cams)]
    lean, keeping = OnlineDetector(g, None, cfg), OnlineDetector(g, None, cfg, keep_views=True)
    for det in (lean, keeping):
        for f, c in zip(frames, cams):
            assert det.process(f, c).ok
    assert not lean.images and not lean.renders and not lean.cues and len(lean.state.views) == len(frames)
    assert set(keeping.images) == set(keeping.renders) == set(keeping.cues) == {"f0", "f1", "f2"}
    assert keeping.renders["f0"].shape == (H, W, 3)



# ---------------------------------------------------------------------------------------
# the pipelined online loop (oscd_core.change.pipeline): the sequential loop's results
# ---------------------------------------------------------------------------------------
class _LocalisesByName:
    """A localiser plug-in: the camera of a frame by name, unlocalised for the others, an
    error for `raise_on`."""

    def __init__(self, cams: dict[str, Camera], raise_on: str | None = None):
        self.cams, self.raise_on = cams, raise_on

    def localise(self, image, camera):
        from oscd_core.pose import PoseResult

        key = float(image[0, 0, 0])   # the frame's id is written in its first pixel
        n = f"f{int(round(key * 100)):02d}"
        if n == self.raise_on:
            raise RuntimeError(f"test: localiser failed on {n}")
        if self.cams.get(n) is None:
            return PoseResult("unlocalised", "test: no matches", timings_ms={"descriptors": 1.0})
        return PoseResult("ok", camera=self.cams[n], inliers=99, timings_ms={"descriptors": 1.0})


def _tagged_round(cams, n=9):
    """n random frames over the three cameras, frame i's id in its first pixel; f04 has no pose
    (unlocalised) and f06 is unreadable."""
    rng = np.random.default_rng(5)
    frames, known = [], {}
    for i in range(n):
        img = rng.random((H, W, 3)).astype(np.float32)
        img[0, 0, 0] = i / 100
        name = f"f{i:02d}"
        frames.append(UnreadableFrame(name, cams[0], "corrupt") if i == 6 else Frame(img, cams[i % 3], name))
        known[name] = None if i == 4 else cams[i % 3]
    return frames, known


def _compare_results(a, b):
    assert [(r.name, r.status, r.reason, r.inliers) for r in a] == [(r.name, r.status, r.reason, r.inliers) for r in b]
    for x, y in zip(a, b):
        assert (x.mask is None) == (y.mask is None), x.name
        if x.mask is not None:
            assert np.array_equal(x.mask, y.mask), x.name


@pytest.mark.parametrize("loop", [{}, {"loop.workers": 0}, {"loop.workers": 2}, {"loop.in_flight": 1}])
def test_pipelined_loop_gives_the_sequential_results(wall_state, loop):
    g, cams, _ = wall_state
    frames, known = _tagged_round(cams)
    cfg = ChangeConfig.preset("cpu", {"cues.feature": "none", "fusion.n_iter": 4, **loop})
    runs = {}
    for seq in (True, False):
        det = OnlineDetector(g, None, cfg, localiser=_LocalisesByName(known))
        runs[seq] = det, list(detect_online(g, None, frames, cfg, detector=det, progress=False, sequential=seq))
    (sd, seq), (pd, pipe) = runs[True], runs[False]
    assert [r.status for r in pipe] == ["ok"] * 4 + ["unlocalised", "ok", "unreadable", "ok", "ok"]
    _compare_results(seq, pipe)
    assert any(r.mask.any() for r in pipe if r.ok)
    assert torch.equal(sd.state.d, pd.state.d) and [v.name for v in pd.state.views] == [v.name for v in sd.state.views]
    assert [r.name for r in pd.results] == [f.name for f in frames]
    r_seq, r_pipe = sd.refine(20), pd.refine(20)
    assert all(np.array_equal(r_seq[n], r_pipe[n]) for n in r_seq)


def test_pipelined_spreads_the_stages_over_the_threads_and_keeps_the_order():
    """`pipelined` on its own: every item's stages run in order and the results come in source
    order, whichever thread ran each stage (stage times drawn at random); the calling thread
    takes stages when it has nothing to consume, so with slow stages and a quick consumer both
    threads run them; no more than `in_flight` items are read beside the one being consumed."""
    rng = np.random.default_rng(0)
    delays = rng.uniform(0.0, 0.01, size=(24, 3))
    ran: dict[int, set[str]] = {0: set(), 1: set(), 2: set()}
    read, consumed, ahead = [], [], []

    def source():
        for i in range(24):
            read.append(i)
            ahead.append(len(read) - len(consumed))
            yield (i, [])

    def stage(k):
        def run(item):
            i, done = item
            time.sleep(delays[i, k])
            ran[k].add(threading.current_thread().name)
            return i, done + [k]
        return run

    def consume(item):
        consumed.append(item[0])
        return item

    out = list(pipelined(source(), [stage(0), stage(1), stage(2)], consume, workers=1, in_flight=3, name="test-pipe"))
    assert out == [(i, [0, 1, 2]) for i in range(24)]
    names = set().union(*ran.values())
    assert names == {"test-pipe-0", threading.current_thread().name}
    assert max(ahead) <= 3 + 1      # counted when read: the one being consumed, and 3 beside it
    assert not [t for t in threading.enumerate() if t.name.startswith("test-pipe")]


def test_pipelined_without_workers_runs_every_stage_in_the_calling_thread():
    ran = set()

    def stage(x):
        ran.add(threading.current_thread().name)
        return x * 2

    assert list(pipelined(range(5), [stage, stage], lambda x: x + 1, workers=0, name="test-pipe")) == [1, 5, 9, 13, 17]
    assert ran == {threading.current_thread().name}


def _online_workers() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("oscd-online")]


def test_pipelined_loop_stops_its_workers_when_the_consumer_stops_early(wall_state):
    g, cams, _ = wall_state
    before = torch.get_num_threads()
    cfg = ChangeConfig.preset("cpu", {"cues.feature": "none", "fusion.n_iter": 1, "loop.threads": before + 1})
    read = []

    def frames():
        rng = np.random.default_rng(0)
        for i in range(1000):
            read.append(i)
            yield Frame(rng.random((H, W, 3)).astype(np.float32), cams[i % 3], f"f{i:03d}")

    poses = {f"f{i:03d}": cams[i % 3] for i in range(1000)}
    gen = detect_online(g, None, frames(), cfg, poses=poses, progress=False)
    got = [next(gen).name for _ in range(2)]
    assert got == ["f000", "f001"] and _online_workers()
    assert torch.get_num_threads() == before + 1     # the loop's setting while it runs ...
    gen.close()
    assert not _online_workers()
    assert torch.get_num_threads() == before         # ... restored when it stops
    assert len(read) <= 2 + cfg.loop.in_flight     # the two results, plus at most the frames in flight


def test_pipelined_loop_raises_a_stage_error_in_order_and_stops(wall_state):
    """An exception in a worker (a localiser plug-in failing) comes out at its frame, after the
    results before it, as in the sequential loop; the workers end, nothing hangs. Unreadable
    and unlocalised frames stay results."""
    g, cams, _ = wall_state
    frames, known = _tagged_round(cams)
    cfg = ChangeConfig.preset("cpu", {"cues.feature": "none", "fusion.n_iter": 1})
    for seq in (True, False):
        det = OnlineDetector(g, None, cfg, localiser=_LocalisesByName(known, raise_on="f07"))
        got = []
        with pytest.raises(RuntimeError, match="localiser failed on f07"):
            for r in detect_online(g, None, frames, cfg, detector=det, progress=False, sequential=seq):
                got.append(r.status)
        assert got == ["ok"] * 4 + ["unlocalised", "ok", "unreadable"], seq
        assert not _online_workers()

    def broken_source():
        yield frames[0]
        raise OSError("test: camera disconnected")

    gen = detect_online(g, None, broken_source(), cfg, poses={"f00": cams[0]}, progress=False)
    assert next(gen).ok
    with pytest.raises(OSError, match="camera disconnected"):
        next(gen)
    assert not _online_workers()


# ---------------------------------------------------------------------------------------
# rounds of any length: views spilled to a scratch folder (oscd_core.change.spill)
# ---------------------------------------------------------------------------------------
def _long_round(g, cams, n=12):
    """n frames cycling over the three cameras with random images (a round longer than the LRU)."""
    rng = np.random.default_rng(3)
    frames = [Frame(rng.random((H, W, 3)).astype(np.float32), cams[i % 3], f"f{i:02d}") for i in range(n)]
    return frames, {f.name: cams[i % 3] for i, f in enumerate(frames)}


def _run(g, frames, poses, hot, scratch, **fusion_over):
    cfg = ChangeConfig.preset("cpu", {"cues.feature": "none", "fusion.n_iter": 5, "fusion.hot_views": hot,
                                      "fusion.scratch_dir": str(scratch),
                                      **{f"fusion.{k}": v for k, v in fusion_over.items()}})
    det = OnlineDetector(g, None, cfg)
    online = {r.name: r.mask for r in detect_online(g, None, frames, cfg, detector=det, poses=poses, progress=False)}
    return det, online


def test_spilled_views_give_the_same_masks_as_in_ram(wall_state, tmp_path):
    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams)
    ram, online_ram = _run(g, frames, poses, 0, tmp_path)
    assert ram.state.cache.folder is None and not any(tmp_path.iterdir())       # 0: nothing spilled
    spill, online_spill = _run(g, frames, poses, 2, tmp_path)
    cache = spill.state.cache
    assert cache.folder is not None and cache.n_hot <= 2 and cache.stats["spilled"] >= len(frames) - 2
    assert cache.stats["loads"] > 0
    assert sum(v.hot for v in spill.state.views) <= 2 + 1     # the last frame's eviction may still be written
    cache.drain()
    assert sum(v.hot for v in spill.state.views) <= 2
    for n in online_ram:
        assert np.array_equal(online_ram[n], online_spill[n]), n
    assert any(m.any() for m in online_ram.values())
    assert torch.equal(ram.state.d, spill.state.d)
    r_ram, r_spill = ram.refine(40), spill.refine(40)
    assert all(np.array_equal(r_ram[n], r_spill[n]) for n in r_ram)
    assert cache.n_hot <= 2


def test_split_gaussians_of_a_spilled_round_give_the_masks_in_ram(wall_state, tmp_path):
    _, cams, _ = wall_state
    g = _coarse_wall()
    frames, poses = _long_round(g, cams)
    split = {"split_min_fraction": 0.1, "split_min_pixels": 2.0, "value_sh_degree": 0}   # splits need one value
    ram, online_ram = _run(g, frames, poses, 0, tmp_path, **split)
    spill, online_spill = _run(g, frames, poses, 2, tmp_path, **split)
    assert ram.state.splits is not None and ram.state.splits.n_split > 0
    assert spill.state.cache.stats["loads"] > 0
    assert all(np.array_equal(online_ram[n], online_spill[n]) for n in online_ram)
    assert torch.equal(ram.state.d, spill.state.d)


def test_refined_masks_keep_each_frames_online_mask(wall_state, tmp_path):
    """`refine_keeps_online`: refinement runs the same steps, and its masks are the refined
    state's united with each frame's online mask (it adds, it does not unflag); off (the
    paper), the refined state's masks alone. Kept through a fork and a pickle (the campaign's
    refine stage refines a fork of the persisted online state)."""
    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams, 6)
    keep, online = _run(g, frames, poses, 0, tmp_path, refine_keeps_online=True)
    plain, online_plain = _run(g, frames, poses, 0, tmp_path, refine_keeps_online=False)
    assert all(np.array_equal(online[n], online_plain[n]) for n in online)
    st = pickle.loads(pickle.dumps(keep.state)).fork()
    r_keep, r_plain = refine(st, 300, progress=None), plain.refine(300)
    assert torch.equal(st.d, plain.state.d)
    state_masks = st.masks()
    for n in online:
        assert np.array_equal(r_keep[n], state_masks[n] | online[n]), n
        assert np.array_equal(r_plain[n], state_masks[n]), n
    assert sum(int((online[n] & ~r_plain[n]).sum()) for n in online) > 0    # refinement unflagged pixels
    assert sum(int((r_plain[n] & ~online[n]).sum()) for n in online) > 0    # and flagged new ones


def test_refinement_fits_one_value_per_gaussian_unless_refine_lobe(wall_state, tmp_path):
    """`refine_lobe` False (the cpu/gpu presets): the online round keeps its direction lobe, and
    refinement continues from the lobe's constant term with one value per Gaussian. Reference: the
    same steps on a fork whose lobe coefficients (and their Adam moments) are zeroed and held at 0."""
    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams, 6)
    det, _ = _run(g, frames, poses, 0, tmp_path)
    cfg = det.state.config
    assert cfg.value_sh_degree == 1 and not cfg.refine_lobe and det.state.d.dim() == 2
    assert float(det.state.d[:, 1:].abs().max()) > 0                # the online round used its lobe
    ours, ref = det.state.fork(), det.state.fork()
    masks = refine(ours, 120, progress=None)
    assert ours.d.dim() == 1 and ours.config.value_sh_degree == 0 and det.state.d.dim() == 2
    for t in (ref.d, ref.exp_avg, ref.exp_avg_sq):
        t[:, 1:] = 0
    for _ in range(120):
        fusion.optimise(ref, 1)
        for t in (ref.d, ref.exp_avg, ref.exp_avg_sq):
            t[:, 1:] = 0
    assert torch.allclose(ours.d, ref.d[:, 0], atol=1e-6), float((ours.d - ref.d[:, 0]).abs().max())
    ref_masks = ref.refined_masks()
    assert all(np.array_equal(masks[n], ref_masks[n]) for n in masks)
    for i in range(len(ours.views)):
        assert torch.allclose(ours.values(i), ref.values(i), atol=1e-6)
    kept = det.state.fork()
    kept.config = kept.config.model_copy(update={"refine_lobe": True})
    refine(kept, 10, progress=None)
    assert kept.d.dim() == 2


def test_long_round_draws_from_a_reservoir_that_stays_in_ram(wall_state, tmp_path, monkeypatch):
    """Beyond `reservoir_views` views, online draws come from a uniform sample of the round
    that stays hot: the online phase reads nothing back from the scratch folder."""
    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams, 30)
    drawn = []
    step = fusion.fusion_step
    monkeypatch.setattr(fusion, "fusion_step", lambda st, i, *a, **k: (drawn.append((len(st.views) - 1, i)),
                                                                         step(st, i, *a, **k))[1])
    det, online = _run(g, frames, poses, 5, tmp_path, reservoir_views=4, refine_block_views=0)
    st, cache = det.state, det.state.cache
    assert len(st.reservoir) == 4 == len(set(st.reservoir)) and max(st.reservoir) < 30
    assert cache.stats["spilled"] > 0 and cache.stats["loads"] == 0      # every draw was hot
    assert cache.stats["prefetched"] == 0                               # and nothing was read ahead for nothing
    assert all(i == k or i < k for k, i in drawn) and len(drawn) == 30 * 5
    assert any(i < k - 5 for k, i in drawn)                             # old frames are still drawn
    # a round no longer than the reservoir draws exactly as without one (the paper's schedule)
    short, _ = _long_round(g, cams, 4)
    a, on_a = _run(g, short, poses, 0, tmp_path, reservoir_views=4)
    b, on_b = _run(g, short, poses, 0, tmp_path, reservoir_views=0)
    assert torch.equal(a.state.d, b.state.d) and all(np.array_equal(on_a[n], on_b[n]) for n in on_a)


def test_heap_of_evicted_views_goes_back_to_the_os(wall_state, tmp_path, monkeypatch):
    """Online, the heap of evicted views is handed back once per 8 of them (a new view mostly
    reuses it); once refinement reads views back, at once (nothing reuses it)."""
    from oscd_core.change import spill

    trims = []
    monkeypatch.setattr(spill, "release_free_memory", lambda: trims.append(1) or True)
    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams, 20)
    det, _ = _run(g, frames, poses, 5, tmp_path, reservoir_views=4, refine_block_views=0)
    spilled = det.state.cache.stats["spilled"]
    assert spilled >= 8 and det.state.cache.stats["loads"] == 0 and len(trims) == spilled // 8
    online = len(trims)
    det.refine(40)
    # at most one per heap view in RAM: the 5 hot ones and the last frame's, written while it was fused
    assert det.state.cache.stats["loads"] > 0 and 0 < len(trims) - online <= 5 + 1
    assert all(v._mapped for v in det.state.views if v.hot and v._file is not None and "val" in v.__dict__)


def test_refinement_of_a_spilled_round_reads_each_view_once_per_pass(wall_state, tmp_path):
    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams, 16)
    counts = {}
    for block in (0, 4):
        det, _ = _run(g, frames, poses, 5, tmp_path / str(block), reservoir_views=4, refine_block_views=block)
        before = det.state.cache.stats["loads"]
        steps = fusion.optimise(det.state, 160)
        counts[block] = det.state.cache.stats["loads"] - before
        assert len(steps) == 160
    assert counts[4] <= 16 < counts[0]                                  # blocks: one read per view and pass
    st = ChangeState.create(g, ChangeConfig.preset("cpu", {"fusion.refine_block_views": 4}).fusion)
    st.views = list(range(10))
    idx = fusion._block_draws(st, 1000, 4)
    assert len(idx) == 1000 and set(idx) == set(range(10))
    assert max(np.bincount(idx)) < 140 and min(np.bincount(idx)) > 60   # about 100 each
    # budgets that do not divide evenly into the blocks (the last block once got a negative share)
    st.views = list(range(998))
    for steps in (1663, 5, 31):
        assert len(fusion._block_draws(st, steps, 31)) == steps


def test_spilled_state_pickles_by_reference_and_continues(wall_state, tmp_path):
    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams)
    ram, _ = _run(g, frames, poses, 0, tmp_path)
    spill, _ = _run(g, frames, poses, 3, tmp_path)
    blob, inline = pickle.dumps(spill.state), pickle.dumps(ram.state)
    per_view = spill.state.views[0]._nbytes
    assert len(blob) < len(inline) - (len(frames) - 1) * per_view     # the arrays stay on disk
    st = pickle.loads(blob)
    assert not any(v.hot for v in st.views)
    a, b = ram.state.fork(), st.fork()
    fusion.optimise(a, 30)
    fusion.optimise(b, 30)
    assert torch.equal(a.d, b.d)
    assert all(np.array_equal(x, y) for x, y in zip(a.masks().values(), b.masks().values()))
    # the folder is kept for the pickle; once it is gone, a clear error (re-run the online stage)
    folder = spill.state.cache.folder
    del spill, st, a, b
    import gc
    import shutil

    gc.collect()
    assert folder.is_dir()
    from oscd_core.change.spill import ScratchError

    first = sorted(folder.glob("*.bin"))[0]
    whole = first.read_bytes()
    first.write_bytes(whole[:100])                     # a truncated file: a clear error, not garbage
    with pytest.raises(ScratchError, match="truncated"):
        pickle.loads(blob).masks()
    first.write_bytes(whole)
    st = pickle.loads(blob)
    shutil.rmtree(folder)
    with pytest.raises(ScratchError, match="re-run the online stage"):
        st.masks()


def test_a_dropped_round_removes_its_scratch_folder_at_once(wall_state, tmp_path):
    """The views hold their cache but the cache holds them weakly: with no reference cycle the
    scratch folder goes as soon as the round's detector is dropped, not whenever the garbage
    collector runs (a process benching or serving several long rounds filled its disk: 22 GB per
    1000-frame round)."""
    import gc

    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams)
    gc.collect()
    gc.disable()
    try:
        det, _ = _run(g, frames, poses, 2, tmp_path)
        det.refine(20)
        folder = det.state.cache.folder
        assert folder is not None and any(folder.glob("*.bin"))
        del det
        assert not folder.exists()
    finally:
        gc.enable()


def test_spill_writes_overlap_the_next_frame_and_a_failed_one_keeps_its_view(wall_state, tmp_path, monkeypatch):
    """Views are written by the spill thread while the next frame is fused: a view leaves RAM
    once its file is written (at the next frame's eviction), one drawn again meanwhile stays;
    a write that fails raises its ScratchError at the next frame and the view keeps its arrays."""
    from oscd_core.change import spill
    from oscd_core.change.spill import ScratchError

    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams, 8)
    threads, write = [], spill.ViewCache._write_file
    monkeypatch.setattr(spill.ViewCache, "_write_file",
                        staticmethod(lambda *a: (threads.append(threading.current_thread().name), write(*a))[1]))
    det, _ = _run(g, frames, poses, 2, tmp_path)
    cache = det.state.cache
    assert len(threads) == cache.stats["spilled"] >= 8 - 2 and all(t.startswith("oscd-spill") for t in threads)
    cache.drain()
    assert not cache._writing
    assert sum(v._file is not None for v in det.state.views) == cache.stats["spilled"]
    assert sum(v.hot for v in det.state.views) <= 2
    files = sorted(cache.folder.glob("*.bin"))
    assert len(files) == cache.stats["spilled"]
    assert sum(f.stat().st_size for f in files) == cache.stats["bytes_written"]
    assert not any(cache.folder.glob(".*.tmp"))

    def fail(folder, key, name, *a):
        raise ScratchError(f"cannot spill view {name!r}: disk full")

    monkeypatch.setattr(spill.ViewCache, "_write_file", staticmethod(fail))
    more, more_poses = _long_round(g, cams, 4)
    more = [Frame(f.image, f.camera, "g" + f.name) for f in more]
    with pytest.raises(ScratchError, match="disk full"):
        list(detect_online(g, None, more, det.config, detector=det,
                           poses={"g" + k: c for k, c in more_poses.items()}, progress=False))
    failed = [v for v in det.state.views if v._key in cache._writing]
    assert failed and all(v.hot and v._file is None for v in failed)   # nothing lost


def test_unwritable_scratch_folder_is_a_clear_error(wall_state, tmp_path):
    from oscd_core.change.spill import ScratchError

    g, cams, _ = wall_state
    frames, poses = _long_round(g, cams, 4)
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    with pytest.raises(ScratchError, match="fusion.scratch_dir"):
        _run(g, frames, poses, 1, blocker)


def test_masks_read_the_changed_share_of_a_partly_transparent_reference(wall_state):
    """m = W·c is the change values weighted by the pixel's blending weights, whose sum is
    R_ref's opacity α: on a survey of low opacity (real captures) m lags behind c, and
    `alpha_floor` reads m / max(α, floor), the changed share of the pixel's reference mass."""
    _, cams, cues = wall_state
    g = _wall()
    g = g.select(torch.arange(len(g)) < len(g) // 2)                     # the front layer alone
    g.opacity_logits = torch.full_like(g.opacity_logits, float(np.log(0.22 / 0.78)))
    masks, alphas = {}, []
    for floor in (1.0, 0.3):
        st = _state(g, cams, cues, min_weight=1e-3, alpha_floor=floor)
        fusion.optimise(st, 60)
        masks[floor] = [st.mask(i) for i in range(len(cams))]
        alphas = [st.reference_alpha(i).numpy() for i in range(len(cams))]
        for i in range(len(cams)):
            m = st.render(i, st.values()).reshape(H, W) / st.reference_alpha(i).clamp_min(floor)
            assert np.array_equal(masks[floor][i], (m.clamp(0, 1) > 0.5).numpy())
    for i, (_, inside) in enumerate(cues):
        assert 0.3 < np.median(alphas[i][inside]) < 0.6                  # partial opacity on the square
        assert masks[1.0][i][inside].mean() < 0.5                        # the fused map alone lags
        assert masks[0.3][i][inside].mean() > 0.9 and masks[0.3][i][~inside].mean() < 0.05
    assert ChangeConfig.preset("paper").fusion.alpha_floor == 1.0
