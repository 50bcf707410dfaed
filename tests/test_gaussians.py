"""Gaussian set: activations, SH, PLY in the INRIA layout (both directions)."""

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from oscd_core.errors import InputError
from oscd_core.gaussians import C0, Gaussians, eval_sh, morton_order


def make(n=50, degree=3, seed=0):
    gen = torch.Generator().manual_seed(seed)
    g = Gaussians.from_points(torch.randn(n, 3, generator=gen), torch.rand(n, 3, generator=gen), sh_degree=degree)
    g.sh = torch.randn(g.sh.shape, generator=gen)
    g.quats = torch.randn(n, 4, generator=gen)
    g.ids = torch.arange(1000, 1000 + n)
    return g


def test_ply_round_trip(tmp_path):
    g = make()
    g.save_ply(tmp_path / "a.ply")
    h = Gaussians.load_ply(tmp_path / "a.ply")
    for name in ("means", "log_scales", "quats", "opacity_logits", "sh"):
        assert torch.equal(getattr(g, name), getattr(h, name)), name
    assert torch.equal(g.ids, h.ids)


def inria_load(path, max_sh_degree=3):
    """What the original 3DGS loader does (GaussianModel.load_ply), restated."""
    v = PlyData.read(str(path)).elements[0]
    xyz = np.stack([np.asarray(v[k]) for k in ("x", "y", "z")], 1)
    dc = np.stack([np.asarray(v[f"f_dc_{i}"]) for i in range(3)], 1)
    rest_names = sorted([p.name for p in v.properties if p.name.startswith("f_rest_")],
                        key=lambda s: int(s.split("_")[-1]))
    assert len(rest_names) == 3 * (max_sh_degree + 1) ** 2 - 3
    rest = np.stack([np.asarray(v[n]) for n in rest_names], 1).reshape(len(xyz), 3, -1)
    scale = np.stack([np.asarray(v[p.name]) for p in v.properties if p.name.startswith("scale_")], 1)
    rot = np.stack([np.asarray(v[p.name]) for p in v.properties if p.name.startswith("rot")], 1)
    return xyz, dc, rest, np.asarray(v["opacity"]), scale, rot


def test_our_ply_loads_in_the_inria_layout(tmp_path):
    g = make()
    g.save_ply(tmp_path / "ours.ply")
    xyz, dc, rest, opac, scale, rot = inria_load(tmp_path / "ours.ply")
    assert np.allclose(xyz, g.means.numpy())
    assert np.allclose(dc, g.sh[:, 0].numpy())
    # INRIA stores f_rest channel-major: (N, 3, K-1)
    assert np.allclose(rest.transpose(0, 2, 1), g.sh[:, 1:].numpy())
    assert np.allclose(opac, g.opacity_logits.numpy())
    assert np.allclose(scale, g.log_scales.numpy()) and np.allclose(rot, g.quats.numpy())
    names = [p.name for p in PlyData.read(str(tmp_path / "ours.ply")).elements[0].properties]
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert names[9:54] == [f"f_rest_{i}" for i in range(45)]
    assert names[54:62] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def test_hand_written_inria_ply_loads(tmp_path):
    # A PLY exactly as the original code writes it: binary little endian, float32 fields.
    n = 4
    names = (["x", "y", "z", "nx", "ny", "nz"] + [f"f_dc_{i}" for i in range(3)]
             + [f"f_rest_{i}" for i in range(45)] + ["opacity"] + [f"scale_{i}" for i in range(3)]
             + [f"rot_{i}" for i in range(4)])
    header = "ply\nformat binary_little_endian 1.0\nelement vertex %d\n" % n
    header += "".join(f"property float {k}\n" for k in names) + "end_header\n"
    rng = np.random.default_rng(0)
    body = rng.normal(size=(n, len(names))).astype("<f4")
    (tmp_path / "inria.ply").write_bytes(header.encode() + body.tobytes())
    g = Gaussians.load_ply(tmp_path / "inria.ply")
    col = {k: body[:, i] for i, k in enumerate(names)}
    assert g.sh_degree == 3 and len(g) == n
    assert np.allclose(g.means.numpy(), np.stack([col["x"], col["y"], col["z"]], 1))
    assert np.allclose(g.sh[:, 0, 1].numpy(), col["f_dc_1"])
    # f_rest_{c*15 + k} is channel c, coefficient k+1
    assert np.allclose(g.sh[:, 1 + 7, 2].numpy(), col[f"f_rest_{2 * 15 + 7}"])
    assert np.allclose(g.quats[:, 3].numpy(), col["rot_3"])
    assert torch.equal(g.ids, torch.arange(n))


def test_bad_ply_is_a_clear_error(tmp_path):
    arr = np.zeros(3, dtype=[("x", "f4"), ("y", "f4")])
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp_path / "pts.ply"))
    with pytest.raises(InputError, match="not a 3DGS PLY"):
        Gaussians.load_ply(tmp_path / "pts.ply")
    with pytest.raises(InputError, match="not found"):
        Gaussians.load_ply(tmp_path / "missing.ply")


def test_sh_degree0_is_dc_and_higher_degrees_vary_with_direction():
    g = make(10, degree=3)
    dirs = torch.nn.functional.normalize(torch.randn(10, 3), dim=-1)
    assert torch.allclose(eval_sh(g.sh, dirs, 0), C0 * g.sh[:, 0])
    assert not torch.allclose(eval_sh(g.sh, dirs, 3), eval_sh(g.sh, -dirs, 3))
    # odd bands flip sign with the direction, even bands do not
    d1 = eval_sh(g.sh[:, :4], dirs, 1) - C0 * g.sh[:, 0]
    d1n = eval_sh(g.sh[:, :4], -dirs, 1) - C0 * g.sh[:, 0]
    assert torch.allclose(d1, -d1n, atol=1e-6)


def test_activations_and_covariance():
    g = make(20)
    R = g.rotations()
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(20, 3, 3), atol=1e-5)
    cov = g.covariances()
    ev = torch.linalg.eigvalsh(cov)
    assert torch.allclose(ev.sort(-1).values, (g.scales ** 2).sort(-1).values, rtol=1e-4, atol=1e-7)
    assert ((g.opacities > 0) & (g.opacities < 1)).all()


def test_morton_order_is_a_spatially_coherent_permutation():
    pts = np.random.default_rng(0).uniform(size=(4096, 3))
    p = morton_order(pts)
    assert sorted(p.tolist()) == list(range(4096))
    step = np.linalg.norm(np.diff(pts[p], axis=0), axis=1).mean()
    rand = np.linalg.norm(np.diff(pts, axis=0), axis=1).mean()
    assert step < 0.3 * rand


def test_a_moved_gaussian_looks_from_every_side_as_before_the_move():
    from oscd_core.camera import Camera
    from oscd_core.render import rasterize

    g = make(80, degree=3, seed=3)
    g.log_scales = torch.full_like(g.log_scales, -2.5)
    a, tilt = 0.9, 0.4
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ \
        np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    t = np.array([0.4, -0.3, 0.2])
    h = g.transformed(R, t)
    assert torch.equal(h.ids, g.ids)
    Rt = torch.as_tensor(R, dtype=torch.float32)
    assert torch.allclose(h.covariances(), Rt @ g.covariances() @ Rt.T, atol=1e-6)
    # a camera moved with the set sees exactly what the unmoved camera saw of the unmoved set
    cam = Camera.look_at([0.3, -4.0, 1.5], [0, 0, 0], [0, 0, 1], 100, 100, 48, 40, 96, 80)
    moved_cam = cam.with_pose(cam.R @ R.T, cam.t - cam.R @ R.T @ t)
    before = rasterize(g, cam, backend="torch").color
    after = rasterize(h, moved_cam, backend="torch").color
    assert before.abs().max() > 0.1 and (before - after).abs().max() < 1e-4
    # the view-dependent colour turned with it: without the SH rotation it would differ
    unturned = rasterize(Gaussians(**{**h.__dict__, "sh": g.sh}), moved_cam, backend="torch").color
    assert (before - unturned).abs().max() > 1e-2
