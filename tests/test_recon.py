"""3DGS training: recover a known Gaussian scene from its renders (METHOD.md §1)."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from oscd_core.camera import Camera
from oscd_core.errors import InputError
from oscd_core.gaussians import Gaussians
from oscd_core.recon.train import TrainConfig, Trainer, train_reference
from oscd_core.render import rasterize


def known_scene(n=400, seed=0):
    gen = torch.Generator().manual_seed(seed)
    pts = torch.rand(n, 3, generator=gen) * 2 - 1
    g = Gaussians.from_points(pts, torch.rand(n, 3, generator=gen), sh_degree=0)
    return replace(g, log_scales=torch.log(torch.rand(n, 3, generator=gen) * 0.12 + 0.04),
                   quats=torch.randn(n, 4, generator=gen), opacity_logits=torch.randn(n, generator=gen) + 1.5)


def ring_cameras(k=20, w=80, h=60):
    cams = []
    for i in range(k):
        a = 2 * np.pi * i / k
        eye = [3.5 * np.cos(a), 0.6 * np.sin(3 * a), 3.5 * np.sin(a)]
        cams.append(Camera.look_at(eye, [0, 0, 0], [0, -1, 0], 0.875 * w, 0.875 * w, w / 2, h / 2, w, h))
    return cams


@pytest.fixture(scope="module")
def trained():
    gt = known_scene()
    cams = ring_cameras()
    with torch.no_grad():
        images = [rasterize(gt, c, background=torch.zeros(3)).color.clamp(0, 1).numpy() for c in cams]
    # SfM-like initialisation: points and colours with noise
    rng = np.random.default_rng(0)
    noisy = gt.means.numpy() + rng.normal(0, 0.05, (len(gt), 3))
    colors = (gt.colors(torch.zeros(3)).numpy() + rng.normal(0, 0.1, (len(gt), 3))).clip(0, 1)
    cfg = TrainConfig.preset("test", holdout_every=5)
    return train_reference(images, cams, noisy, colors, cfg, progress=False)


def test_training_recovers_held_out_views(trained):
    assert trained.heldout_views and trained.psnr_heldout >= 25.0, trained.psnr_heldout
    assert trained.psnr_train >= trained.psnr_heldout - 3.0


def test_training_keeps_stable_unique_ids(trained):
    ids = trained.gaussians.ids
    assert len(torch.unique(ids)) == len(ids)


def test_densification_clones_and_splits_with_adam_state():
    g = known_scene(50)
    cfg = TrainConfig.preset("test")
    tr = Trainer(g, cfg, extent=1.0)
    cam = ring_cameras(1)[0]
    out = rasterize(tr.gaussians(), cam)
    out.color.sum().backward()
    tr.opt.step()
    tr.add_stats(out, cam.width, cam.height)
    tr.grad_accum[:] = 1.0          # every visible Gaussian over the threshold
    tr.denom[:] = 1.0
    small = tr.p["log_scales"].detach().exp().max(1).values <= cfg.percent_dense * tr.extent
    n_small = int(small.sum())
    with torch.no_grad():
        tr.p["opacity_logits"][:] = 3.0  # nothing pruned for transparency
    tr.densify_and_prune(prune_big=False)
    n_big = 50 - n_small
    assert len(tr) == 50 + n_small + n_big          # clones add one, splits replace one by two
    for group in tr.opt.param_groups:
        p = group["params"][0]
        assert p.shape[0] == len(tr) and tr.opt.state[p]["exp_avg"].shape == p.shape
    assert len(torch.unique(tr.ids)) == len(tr)


def test_densification_does_not_depend_on_the_global_generator():
    """Split samples come from the trainer's own seeded stream: whatever drew from torch's
    global generator before (a model built lazily, another stage), the result is the same."""
    def split_once(draws_before: int) -> torch.Tensor:
        torch.randn(draws_before)
        tr = Trainer(known_scene(50), TrainConfig.preset("test").model_copy(update={"percent_dense": 0.0}),
                     extent=1.0)
        tr.grad_accum[:] = 1.0
        tr.denom[:] = 1.0
        with torch.no_grad():
            tr.p["opacity_logits"][:] = 3.0
        tr.densify_and_prune(prune_big=False)
        return tr.p["means"].detach().clone()

    a, b = split_once(0), split_once(1000)
    assert len(a) == 100 and torch.equal(a, b)


def test_mismatched_inputs_are_clear_errors():
    cams = ring_cameras(3)
    with pytest.raises(InputError, match="one camera per image"):
        train_reference([np.zeros((60, 80, 3), np.float32)], cams, np.zeros((5, 3)))
    with pytest.raises(InputError, match="does not match its camera"):
        train_reference([np.zeros((10, 10, 3), np.float32)] * 3, cams, np.random.rand(5, 3), config="test")
