"""Change-guided scene update (METHOD.md §5) on a hand-built scene with exact ground truth.

The reference is a textured ground of flat Gaussians plus box B; the round removes B
and adds box A, and dims the light by 10 %. Inference images are renders of the true
new scene, masks the exact first-hit silhouettes of A (after) and B (before).
"""

import numpy as np
import pytest
import torch

from oscd_core.camera import Camera
from oscd_core.gaussians import Gaussians, rgb_to_sh
from oscd_core.metrics import psnr
from oscd_core.render import blend_weights, rasterize
from oscd_core.update import UpdateConfig, update_scene
from oscd_core.update.masks import dilate_mask, erode_mask, scaled_kernel, update_masks
from oscd_core.update.removal import select_removed
from oscd_core.update.seed import carve_changed, seed_new_geometry

A_CENTER, B_CENTER, HALF = np.array([-0.6, -0.3]), np.array([0.8, 0.5]), 0.25
GEOMETRY = ("means", "log_scales", "quats", "opacity_logits")


def blob(centers, colors, scale, opacity_logit=4.0):
    n = len(centers)
    sh = torch.zeros(n, 1, 3)
    sh[:, 0] = rgb_to_sh(torch.as_tensor(colors, dtype=torch.float32))
    s = torch.as_tensor(scale, dtype=torch.float32).expand(n, 3)
    return Gaussians(torch.as_tensor(centers, dtype=torch.float32), torch.log(s).clone(),
                     torch.tensor([1.0, 0, 0, 0]).repeat(n, 1), torch.full((n,), opacity_logit), sh,
                     torch.zeros(n, dtype=torch.int64))


def ground(rng, step=0.08, half=2.0):
    xs = np.arange(-half, half + 1e-9, step)
    X, Y = np.meshgrid(xs, xs)
    checker = (np.floor(X.ravel() / 0.32) + np.floor(Y.ravel() / 0.32)) % 2
    col = 0.25 + 0.4 * checker[:, None] + rng.uniform(-0.15, 0.15, (X.size, 3))
    return blob(np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1), col.clip(0, 1), [step * 0.7, step * 0.7, 0.01])


def box(rng, center_xy, base_rgb, size=2 * HALF, step=0.05):
    """The four sides and the top of a box standing on the ground (no underside)."""
    g = np.arange(-size / 2, size / 2 + 1e-9, step)
    pts = []
    for a in g:
        for b in g:
            for f in (-size / 2, size / 2):
                pts += [(a, f, b), (f, a, b)] + ([(a, b, f)] if f > 0 else [])
    p = np.unique(np.round(np.array(pts), 6), axis=0) + [center_xy[0], center_xy[1], size / 2]
    col = np.asarray(base_rgb) + rng.uniform(-0.2, 0.2, (len(p), 3))
    return blob(p, col.clip(0, 1), [step * 0.7] * 3)


def ring_cameras(n=8, w=120, h=90, radius=3.2, height=2.2):
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        eye = [radius * np.cos(a), radius * np.sin(a), height]
        cams.append(Camera.look_at(eye, [0, 0, 0.2], [0, 0, 1], 0.9 * w, 0.9 * w, w / 2, h / 2, w, h))
    return cams


def indicator(g, rows, cam):
    v = torch.zeros(len(g), 1)
    v[rows] = 1.0
    return rasterize(g, cam, backend="numba", override_color=v).color[..., 0]


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    gr = ground(rng)
    A = box(rng, A_CENTER, (0.85, 0.3, 0.1))
    B = box(rng, B_CENTER, (0.1, 0.3, 0.85))
    ng = len(gr)
    ref = Gaussians.concat([gr, B])
    ref.ids = torch.arange(len(ref))
    post = Gaussians.concat([gr, A])
    cams = ring_cameras()
    frames, masks, occluded = [], [], torch.zeros(ng, dtype=torch.bool)
    with torch.no_grad():
        for c in cams:
            image = (0.9 * rasterize(post, c, backend="numba").color).clamp(0, 1).numpy()
            in_a = indicator(post, slice(ng, None), c) > 0.5
            in_b = indicator(ref, slice(ng, None), c) > 0.5
            frames.append((image, c))
            masks.append((in_a | in_b).numpy())
            # ground Gaussians that A hides in this view ("behind the added object")
            bw = blend_weights(gr, c, min_weight=1 / 255)
            occluded[bw.gaussian[in_a.reshape(-1)[bw.pixel]]] = True
    A_new = A.detach()
    A_new.ids = torch.arange(len(ref), len(ref) + len(A))
    return {"ref": ref, "n_ground": ng, "n_b": len(B), "A": A_new, "frames": frames, "masks": masks,
            "cams": cams, "behind_a": occluded}


CONFIG = UpdateConfig.preset("cpu", dilate_px=7, erode_px=5, kernel_side=0, selective_iterations=150, global_iterations=40,
                             max_new_points=1500)


RELOCATE = CONFIG.model_copy(update={"relocate_moved": True})


@pytest.fixture(scope="module")
def updated(scene):
    return update_scene(scene["ref"], scene["frames"], scene["masks"], CONFIG, next_id=50_000, progress=False)


def footprint_distance(means, center):
    return np.abs(means[:, :2] - center).max(1) - HALF


def test_masks_dilate_for_targets_and_erode_for_removal():
    m = np.zeros((60, 60), bool)
    m[20:40, 20:40] = True
    d, e = update_masks(m, 23, 5)
    assert d.sum() > m.sum() > e.sum() > 0 and (d >= m).all() and (e <= m).all()
    assert d[30, 39 + 11] and not d[30, 39 + 12]           # 23×23 ellipse: radius 11
    assert (dilate_mask(m, 1) == m).all() and (erode_mask(m, 0) == m).all()
    # kernels stated at a 640-px side shrink with the working size (odd, at least 3)
    assert [scaled_kernel(23, s, 640) for s in (1008, 640, 320, 160)] == [23, 23, 13, 7]
    assert scaled_kernel(5, 160, 640) == 3 and scaled_kernel(23, 160, 0) == 23
    d_small, _ = update_masks(m, 23, 5, kernel_side=640)
    assert m.sum() < d_small.sum() < d.sum()


def test_seed_points_lie_in_the_changed_volumes(scene):
    cams, images = scene["cams"], [f for f, _ in scene["frames"]]
    masks = [dilate_mask(m, 7) for m in scene["masks"]]
    depth = []
    with torch.no_grad():
        for c in cams:
            out = rasterize(scene["ref"], c, backend="numba")
            depth.append((out.depth / out.alpha.clamp_min(1e-6)).numpy())
    seeds = seed_new_geometry(images, cams, masks, depth, CONFIG)
    assert len(seeds) > 200
    near = np.minimum(footprint_distance(seeds.points, A_CENTER), footprint_distance(seeds.points, B_CENTER))
    assert np.mean(near < 0.3) > 0.9
    assert np.mean((seeds.points[:, 2] > -0.2) & (seeds.points[:, 2] < 0.8)) > 0.9


def test_photo_consistent_carving_finds_the_revealed_ground_not_the_visual_hull(scene):
    """Where box B was removed the masks' visual hull is B's old volume, which no view sees now:
    plain carving fills it; photo-consistent carving (`carve_photo`) puts the points on the ground
    the frames show there. At added box A both lie in A's volume."""
    cams, images = scene["cams"], [f for f, _ in scene["frames"]]
    depth = []
    with torch.no_grad():
        for c in cams:
            out = rasterize(scene["ref"], c, backend="numba")
            depth.append((out.depth / out.alpha.clamp_min(1e-6)).numpy())
    heights = {}
    for photo in (None, 0.05):
        cfg = CONFIG.model_copy(update={"carve_photo": photo})
        seeds = carve_changed(images, cams, scene["masks"], depth, cfg, np.random.default_rng(0))
        in_b = footprint_distance(seeds.points, B_CENTER) < 0
        in_a = footprint_distance(seeds.points, A_CENTER) < 0
        assert in_b.sum() > 30 and in_a.sum() > 30
        heights[photo] = (seeds.points[in_b, 2], seeds.points[in_a, 2])
    hull_b, photo_b = heights[None][0], heights[0.05][0]
    assert np.mean(hull_b > 0.2) > 0.3                       # plain carving: B's empty volume
    assert np.mean(np.abs(photo_b) < 0.1) > 0.7              # photo-consistent: the ground it revealed (0.18 plain)
    assert np.mean((heights[0.05][1] > -0.1) & (heights[0.05][1] < 0.6)) > 0.8   # A: its own volume


def test_official_rule_deletes_the_ground_behind_an_added_object_ours_keeps_it(scene):
    ref, ng = scene["ref"], scene["n_ground"]
    ero = [erode_mask(m, 5) for m in scene["masks"]]
    ours = select_removed(ref, scene["A"], scene["cams"], ero, CONFIG, scene["masks"])
    paper = select_removed(ref, scene["A"], scene["cams"], scene["masks"], UpdateConfig.preset("paper"))
    behind = torch.nonzero(scene["behind_a"]).squeeze(1)
    outside = torch.from_numpy(footprint_distance(ref.means[behind].numpy(), A_CENTER) > 0.05)
    assert len(behind) > 100 and outside.sum() > 50
    assert ours[behind[outside]].float().mean() < 0.02 and ours[behind].float().mean() < 0.1
    assert paper[behind[outside]].float().mean() > 0.3
    assert paper[ng:].float().mean() > 0.9     # B goes (ours needs the new surface there: the full update)


def test_added_object_gets_new_gaussians_and_the_ground_behind_it_stays(scene, updated):
    res = updated.gaussians
    added = torch.from_numpy(np.isin(res.ids.numpy(), updated.added_ids))
    in_a = footprint_distance(res.means[added].numpy(), A_CENTER) < 0.1
    assert in_a.sum() > 200
    ground = scene["ref"].select(slice(0, scene["n_ground"]))
    behind = ground.ids[scene["behind_a"]].numpy()
    outside = footprint_distance(ground.means[scene["behind_a"]].numpy(), A_CENTER) > 0.05
    assert np.isin(behind[outside], updated.removed_ids).mean() < 0.02
    # the updated scene shows A where the frames do
    for (image, cam), mask in zip(scene["frames"][:3], scene["masks"]):
        out = rasterize(res, cam, backend="numba").color.clamp(0, 1).numpy()
        ref_out = rasterize(scene["ref"], cam, backend="numba").color.clamp(0, 1).numpy()
        assert psnr(out[mask], image[mask]) > psnr(ref_out[mask], image[mask]) + 3.0


def test_removed_object_goes_and_nothing_else(scene, updated):
    ng = scene["n_ground"]
    b_ids = np.arange(ng, ng + scene["n_b"])
    assert np.isin(b_ids, updated.removed_ids).mean() > 0.85
    gone_ground = scene["ref"].means[np.setdiff1d(updated.removed_ids, b_ids)].numpy()
    near = np.minimum(footprint_distance(gone_ground, A_CENTER), footprint_distance(gone_ground, B_CENTER))
    assert (near < 0.25).all() and len(gone_ground) < 0.03 * ng


def test_unchanged_gaussians_keep_their_geometry_bit_for_bit(scene, updated):
    ref, res = scene["ref"], updated.gaussians
    ids, ri, oi = np.intersect1d(ref.ids.numpy(), res.ids.numpy(), return_indices=True)
    frozen = ~np.isin(ids, updated.reshaped_ids)
    assert frozen.sum() > 200
    for name in GEOMETRY:
        assert torch.equal(getattr(ref, name)[ri[frozen]], getattr(res, name)[oi[frozen]]), name
    # Gaussians whose centre projects into no view's (widely) dilated mask touch no changed pixel
    touched = np.zeros(len(ids), bool)
    for (_, cam), mask in zip(scene["frames"], scene["masks"]):
        wide = dilate_mask(mask, 7 + 6)
        uv, z = cam.project(ref.means[ri].numpy())
        c, r = np.floor(uv).astype(int).T
        inside = (z > 0) & (c >= 0) & (c < cam.width) & (r >= 0) & (r < cam.height)
        touched[inside] |= wide[r[inside], c[inside]]
    assert (~touched).sum() > 200 and frozen[~touched].all()
    assert len(updated.adapted_ids) > 100          # their colours followed the dimmer light
    assert np.isin(updated.adapted_ids, ids[frozen]).all()


def test_new_ids_never_collide(scene, updated):
    ids = updated.gaussians.ids.numpy()
    assert len(np.unique(ids)) == len(ids)
    assert len(updated.added_ids) and updated.added_ids.min() >= 50_000
    assert updated.next_id > ids.max()
    again = update_scene(updated.gaussians, scene["frames"][:2], [np.zeros((90, 120), bool)] * 2, CONFIG,
                         next_id=updated.next_id, progress=False)
    assert again.next_id == updated.next_id and torch.equal(again.gaussians.means, updated.gaussians.means)


def test_update_is_deterministic_for_a_seed(scene, updated):
    again = update_scene(scene["ref"], scene["frames"], scene["masks"], CONFIG, next_id=50_000, progress=False)
    for name in GEOMETRY + ("sh", "ids"):
        assert torch.equal(getattr(again.gaussians, name), getattr(updated.gaussians, name)), name


def test_benchmark_mean_has_the_documented_shape():
    from oscd_core.eval.update import METRICS, mean_update_scores

    row = {k: 1.0 for k in METRICS}
    scenes = {"a": {m: dict(row) for m in ("reference", "scratch", "paper", "ours")}
              | {"fading_db": {"ours": 0.0}, "fading_db_all_unseen": {"ours": 0.4}},
              "b": {m: dict(row, psnr=3.0, lpips=None) for m in ("reference", "scratch", "paper", "ours")}
              | {"fading_db": {"ours": 0.2}, "fading_db_all_unseen": {"ours": 0.6}}}
    mean = mean_update_scores(scenes)
    assert set(mean) == {"reference", "scratch", "paper", "ours", "fading_db", "fading_db_all_unseen", "targets"}
    assert mean["ours"]["psnr"] == 2.0 and mean["ours"]["lpips"] == 1.0 and mean["fading_db"]["ours"] == 0.1
    assert mean["fading_db_all_unseen"]["ours"] == 0.5
    # a `--variant` run: scored beside ours, with its own targets
    scenes["a"]["variant"] = dict(row, psnr=2.0, seconds=0.5)
    scenes["a"]["fading_db"]["variant"] = 0.3
    mean = mean_update_scores(scenes)
    assert mean["variant"]["psnr"] == 2.0 and mean["targets_variant"]["psnr_over_scratch"] == 0.0
    assert mean["targets_variant"]["time_ratio"] == 2.0 and mean["targets_variant"]["fading_db"] == 0.3
    assert mean["targets"]["psnr_over_scratch"] == 0.0 and mean["targets"]["fading_db"] == 0.1


def test_the_benchmark_states_the_issue_targets():
    from oscd_core.eval.update import update_targets

    scores = {"scratch": {"psnr": 30.0, "lpips": 0.2, "psnr_changed": 29.0, "seconds": 400.0},
              "paper": {"psnr": 25.0, "lpips": 0.3, "psnr_changed": 20.0, "seconds": 100.0},
              "ours": {"psnr": 30.5, "lpips": 0.19, "psnr_changed": 28.0, "seconds": 200.0},
              "fading_db": {"ours": 0.05}}
    t = update_targets(scores)
    assert t == {"psnr_over_scratch": 0.5, "psnr_over_paper": 5.5, "lpips_over_scratch": -0.01,
                 "psnr_changed_over_scratch": -1.0, "time_ratio": 2.0, "fading_db": 0.05}
    scores["ours"]["lpips"] = None
    del scores["paper"]
    t = update_targets(scores)
    assert t["lpips_over_scratch"] is None and t["psnr_over_paper"] is None and t["time_ratio"] == 2.0


def test_the_fading_check_leaves_out_where_the_round_changed_the_site(tmp_path):
    """At a survey view the image hull of a changed object's 3D box is no longer what the survey
    photo shows; a real capture (no manifest) has no such region."""
    from oscd_core.camera import Camera
    from oscd_core.eval.campaign import changes_hull
    from oscd_core.eval.update import round_changes

    cam = Camera.look_at([0, 0, -5.0], [0, 0, 0], [0, -1, 0], 50.0, 50.0, 32, 24, 64, 48)
    box = {"min": [-0.5, -0.5, -0.5], "max": [0.5, 0.5, 0.5]}
    hull = changes_hull(cam, [{"box_before": box, "box_after": None}])
    assert hull[24, 32] and not hull[0, 0] and 0.02 < hull.mean() < 0.2
    moved = changes_hull(cam, [{"box_before": box, "box_after": {"min": [1.5, -0.5, -0.5], "max": [2.5, 0.5, 0.5]}}])
    assert (moved & hull).sum() == hull.sum() and moved.sum() > 1.5 * hull.sum()
    assert not changes_hull(cam, []).any()
    assert round_changes(tmp_path) == []


def relit_ground(seed: int, n_cams: int, gain: float, bias: float):
    """The ground, ring cameras and its renders under another light (gain · colour + bias)."""
    g = ground(np.random.default_rng(seed))
    g.ids = torch.arange(len(g))
    cams = ring_cameras(n_cams)
    with torch.no_grad():
        outs = [rasterize(g, c, backend="numba") for c in cams]
        targets = [(gain * o.color + bias * o.alpha[..., None]).clamp(0, 1) for o in outs]
    return g, cams, targets


def test_colour_fit_follows_a_light_change_without_touching_geometry():
    from oscd_core.update.appearance import fit_colors

    g, cams, targets = relit_ground(1, 4, 0.8, 0.05)        # dimmer, bluish-grey
    keep = [np.ones((c.height, c.width), bool) for c in cams]
    rows = torch.ones(len(g), dtype=torch.bool)
    rows[::7] = False                                   # rows that must not move
    fit = fit_colors(g, rows, targets, cams, keep, prior=0.3, iterations=60)
    out = fit.gaussians
    for name in GEOMETRY:
        assert torch.equal(getattr(out, name), getattr(g, name)), name
    assert torch.equal(out.sh[~rows], g.sh[~rows]) and torch.equal(out.sh[:, 1:], g.sh[:, 1:])
    assert fit.relative_residual < 1e-2
    with torch.no_grad():
        before = np.mean([psnr(rasterize(g, c, backend="numba").color.numpy(), t.numpy()) for c, t in zip(cams, targets)])
        after = np.mean([psnr(rasterize(out, c, backend="numba").color.numpy(), t.numpy()) for c, t in zip(cams, targets)])
    assert after > before + 10.0


def test_colour_fit_leaves_unseen_gaussians_exactly_as_they_were():
    from oscd_core.update.appearance import fit_colors

    g, cams, targets = relit_ground(2, 3, 0.7, 0.0)
    keep = [np.zeros((c.height, c.width), bool) for c in cams]
    for k in keep:
        k[:, : k.shape[1] // 2] = True                  # only the left halves supervise
    seen, supervised = torch.zeros(len(g), dtype=torch.bool), torch.zeros(len(g), dtype=torch.bool)
    for c, k in zip(cams, keep):
        bw = blend_weights(g, c, min_weight=1e-3)
        seen[bw.gaussian] = True
        supervised[bw.gaussian[torch.from_numpy(k.reshape(-1))[bw.pixel]]] = True
    assert (seen & ~supervised).sum() > 30             # seen, but only at pixels that do not supervise
    fit = fit_colors(g, torch.ones(len(g), dtype=torch.bool), targets, cams, keep)
    moved = (fit.delta != 0).any(1)
    assert moved.any() and not (moved & ~supervised).any()
    assert fit.delta[moved].mean() < 0                  # the targets are darker


def test_colour_fit_anchors_hold_the_colours_that_render_them():
    """Anchors (a survey view's pixels the round never saw) hold the colours that render them:
    with a heavy anchor weight the relit fit changes the anchored half of that view far less
    than without anchors, and the other half of the view still follows the light."""
    from oscd_core.update.appearance import fit_colors

    g, cams, targets = relit_ground(3, 4, 0.8, 0.05)
    round_cams, round_targets, survey = cams[:3], targets[:3], cams[3]
    keep = [np.ones((c.height, c.width), bool) for c in round_cams]
    anchored = np.zeros((survey.height, survey.width), bool)
    anchored[:, : survey.width // 2] = True
    rows = torch.ones(len(g), dtype=torch.bool)

    def change_at_survey(fit):
        with torch.no_grad():
            a = rasterize(g, survey, backend="numba").color
            b = rasterize(fit.gaussians, survey, backend="numba").color
        d = (a - b).abs().mean(-1).numpy()
        return d[anchored].mean(), d[~anchored].mean()

    free = fit_colors(g, rows, round_targets, round_cams, keep, iterations=60)
    held = fit_colors(g, rows, round_targets, round_cams, keep, iterations=60,
                      anchors=[(survey, anchored)], anchor_weight=100.0)
    off = fit_colors(g, rows, round_targets, round_cams, keep, iterations=60,
                     anchors=[(survey, anchored)], anchor_weight=0.0)
    assert torch.equal(off.delta, free.delta)                    # weight 0: no anchor term
    (free_in, free_out), (held_in, held_out) = change_at_survey(free), change_at_survey(held)
    assert free_in > 0.02 and held_in < 0.3 * free_in
    assert held_out > 0.5 * free_out
    for name in GEOMETRY:
        assert torch.equal(getattr(held.gaussians, name), getattr(g, name)), name


def test_schedule_budgets_steps_per_training_frame_up_to_the_caps():
    cpu = UpdateConfig.preset("cpu")
    few, many = cpu.schedule(5), cpu.schedule(40)
    assert (few.selective_iterations, few.global_iterations) == (300, 100)
    assert (many.selective_iterations, many.global_iterations) == (cpu.selective_iterations, cpu.global_iterations)
    assert few.schedule(40).selective_iterations == 300          # a resolved schedule stays as it is
    gpu = UpdateConfig.preset("gpu").schedule(5)
    assert (gpu.selective_iterations, gpu.global_iterations) == (3000, 1000)


def _half_seen_ground():
    """(ground with ids, [a survey camera], its unseen pixels): the round's two cameras look at one side of
    the ground, the survey camera at all of it."""
    from oscd_core.update.unseen import unseen_pixels

    gr = ground(np.random.default_rng(3))
    gr.ids = torch.arange(len(gr))
    w, h = 120, 90
    round_cams = [Camera.look_at([-1.6, y, 2.4], [-1.2, y, 0.0], [0, 0, 1], 0.9 * w, 0.9 * w, w / 2, h / 2, w, h)
                  for y in (-0.3, 0.3)]
    survey = [Camera.look_at([0.0, -3.0, 2.6], [0.0, 0.0, 0.0], [0, 0, 1], 0.9 * w, 0.9 * w, w / 2, h / 2, w, h)]
    return gr, survey, unseen_pixels(gr, round_cams, survey)


def test_new_gaussians_over_what_the_round_never_saw_are_found():
    """unseen.unsupported_new: from a survey view, a new blob in front of ground that no
    frame of the round saw is unsupported; one in front of ground the round saw is not, and
    reference rows never are."""
    from oscd_core.update.unseen import unsupported_new

    gr, survey, unseen = _half_seen_ground()
    assert 0.05 < unseen[0].mean() < 0.9           # the survey view sees both parts of the ground
    new = blob([[1.2, 0.0, 0.6], [-1.2, 0.0, 0.3]], [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0)], [0.12, 0.12, 0.12])
    both = Gaussians.concat([gr, new])
    is_new = torch.zeros(len(both), dtype=torch.bool)
    is_new[len(gr):] = True
    drop = unsupported_new(both, is_new, survey, unseen, 0.5)
    assert drop.tolist()[-2:] == [True, False]
    assert not drop[:len(gr)].any()
    none = unsupported_new(both, torch.zeros(len(both), dtype=torch.bool), survey, unseen, 0.5)
    assert not none.any()


def test_unsupported_new_gaussians_layered_behind_each_other_are_all_found():
    """unseen.unsupported_new with passes: a small new blob hidden from the survey view behind a large
    opaque one, both over ground no frame of the round saw. One pass finds only the front one (the
    other's weight there is what the front one lets through); the next pass, without it, finds the
    one behind; the ground is never dropped."""
    from oscd_core.update.unseen import unsupported_new

    gr, survey, unseen = _half_seen_ground()
    eye, front = np.asarray(survey[0].center, np.float64), np.array([1.2, 0.0, 0.6])
    layers = Gaussians.concat([blob(front[None], [(1.0, 0.0, 0.0)], [0.3] * 3, opacity_logit=8.0),
                               blob((eye + 1.12 * (front - eye))[None], [(0.0, 0.0, 1.0)], [0.05] * 3)])
    both = Gaussians.concat([gr, layers])
    is_new = torch.zeros(len(both), dtype=torch.bool)
    is_new[len(gr):] = True
    one = unsupported_new(both, is_new, survey, unseen, 0.5)
    assert one.tolist()[-2:] == [True, False]
    found = unsupported_new(both, is_new, survey, unseen, 0.5, max_passes=20)
    assert found.tolist()[-2:] == [True, True]
    assert not found[:len(gr)].any()


def test_colours_outside_the_change_can_be_left_to_the_least_squares(scene, updated):
    """`global_color_unchanged` "none": the global step trains colours of the changed region only,
    so every Gaussian outside it keeps the colour least squares' result bit for bit (the
    default's Adam steps move them further: measured here, so the check can fail)."""
    cfg = CONFIG.model_copy(update={"global_color_unchanged": "none"})
    fit_only = update_scene(scene["ref"], scene["frames"], scene["masks"],
                            CONFIG.model_copy(update={"global_iterations": 0}), next_id=50_000, progress=False)
    left = update_scene(scene["ref"], scene["frames"], scene["masks"], cfg, next_id=50_000, progress=False)
    base = fit_only.gaussians

    def outside(res):
        ids, bi, oi = np.intersect1d(base.ids.numpy(), res.gaussians.ids.numpy(), return_indices=True)
        keep = ~np.isin(ids, res.reshaped_ids) & np.isin(ids, scene["ref"].ids.numpy())   # kept, not moved
        return base.sh[bi[keep]], res.gaussians.sh[oi[keep]]

    a, b = outside(left)
    assert len(a) > 200 and torch.equal(a, b)
    a, b = outside(updated)
    assert not torch.equal(a, b)
    assert len(left.adapted_ids) > 100                    # the least squares still followed the dimmer light


def test_seen_mode_leaves_faint_gaussians_their_colour():
    """`global_color_unchanged` 'seen': outside the change, Adam recolours only Gaussians with a
    blending weight ≥ 1/255 at some pixel; 'visible' also moves the faint ones (a layer under
    the ground, which the round barely sees and the survey may see well) as far as Adam's
    normalised steps go."""
    from oscd_core.camera import scene_extent
    from oscd_core.update.optimise import changed_region, optimise_merged

    rng = np.random.default_rng(3)
    top, under = ground(rng), ground(rng, half=1.2)
    top.log_scales[:, :2] = float(np.log(0.15))               # an opaque cover: under it weights < 1/255
    under.means[:, 2] -= 0.03
    g = Gaussians.concat([top, under])
    g.ids = torch.arange(len(g))
    cams = ring_cameras(4)
    with torch.no_grad():
        targets = [(0.8 * rasterize(g, c, backend="numba").color).clamp(0, 1) for c in cams]
    seen = changed_region(g, cams, None, 1 / 255)
    faint = changed_region(g, cams, None, 1e-9) & ~seen
    assert faint.sum() > 50 and seen.sum() > 500
    moved = {}
    for mode in ("visible", "seen"):
        cfg = UpdateConfig.preset("cpu", global_iterations=30, global_color_unchanged=mode, replay_every=0)
        out, _, _ = optimise_merged(g, torch.zeros(len(g), dtype=torch.bool), targets, cams, scene_extent(cams), cfg,
                                    len(g), progress=False)
        assert torch.equal(out.means, g.means)
        moved[mode] = (out.sh != g.sh).reshape(len(g), -1).any(1)
    assert moved["visible"][faint].float().mean() > 0.9
    assert not moved["seen"][faint].any() and moved["seen"][seen].float().mean() > 0.9


def test_a_moved_object_keeps_its_surveyed_shape_and_gets_fresh_ids():
    """B moves 0.6 m and turns 30°; the round sees it from one side only and rebuilt that side
    (noisily). Its surveyed Gaussians, far sides included, replace the rebuilt ones; a red box the
    round added stays as rebuilt."""
    from scipy.spatial import cKDTree

    from oscd_core.update.optimise import changed_region
    from oscd_core.update.relocate import relocate_moved

    rng = np.random.default_rng(1)
    gr, B = ground(rng), box(rng, B_CENTER, (0.1, 0.3, 0.85))
    face = B.means[:, 0] > B_CENTER[0] + HALF - 0.01           # one yellow side: B has one way to stand
    B.sh[face, 0] = rgb_to_sh(torch.tensor([0.9, 0.8, 0.1]))
    ref = Gaussians.concat([gr, B])
    ref.ids = torch.arange(len(ref))
    ng = len(gr)
    c30, s30 = np.cos(np.pi / 6), np.sin(np.pi / 6)
    turn = np.array([[c30, -s30, 0], [s30, c30, 0], [0, 0, 1]])
    centre = np.array([*B_CENTER, HALF])
    moved = B.transformed(turn, centre + np.array([-0.5, -0.35, 0.0]) - turn @ centre)
    red = box(rng, A_CENTER, (0.85, 0.3, 0.1))
    post = Gaussians.concat([gr, moved, red])
    cams = [c for i, c in enumerate(ring_cameras(12, w=160, h=120)) if i in (7, 8, 9, 10, 11)]   # one side
    images, targets = [], []
    with torch.no_grad():
        for c in cams:
            images.append(rasterize(post, c, backend="numba").color.clamp(0, 1))
            targets.append(((indicator(post, slice(ng, None), c) > 0.5)
                            | (indicator(ref, slice(ng, None), c) > 0.5)).numpy())
    seen_ref = changed_region(ref, cams, None, 1 / 255)
    removed = seen_ref.clone()
    removed[:ng] = False                                # the removal rule took B's seen side
    seen_post = changed_region(post, cams, None, 1 / 255)
    rebuilt = post.select(torch.nonzero(seen_post[ng:]).squeeze(1) + ng)
    rebuilt.means = rebuilt.means + 0.01 * torch.randn(rebuilt.means.shape, generator=torch.Generator().manual_seed(0))
    rebuilt.ids = torch.arange(60_000, 60_000 + len(rebuilt))
    new, removed_after, tried, moved_ids, nid = relocate_moved(ref, removed, rebuilt, images, cams, targets,
                                                               RELOCATE, 70_000)
    accepted = [r for r in tried if r.accepted]
    assert len(accepted) == 1 and abs(accepted[0].record()["turn_deg"] - 30) < 3
    assert len(moved_ids) and moved_ids.min() >= 70_000 and nid == 70_000 + len(moved_ids)
    # every Gaussian of B is gone from its old place and stands where B went, the sides no frame saw too
    assert removed_after[ng:].float().mean() > 0.9 and not removed_after[:ng].any()
    mine = new.select(torch.from_numpy(np.isin(new.ids.numpy(), moved_ids)))
    d, _ = cKDTree(mine.means.numpy()).query(moved.means.numpy())
    unseen = ~changed_region(moved, cams, None, 1 / 255).numpy()
    above = moved.means[:, 2].numpy() > 0.06          # the floor's band does not move (the floor stays)
    assert unseen.sum() > 50 and (d[above] < 0.02).mean() > 0.95 and (d[unseen & above] < 0.02).mean() > 0.95
    # the rebuilt side of B is replaced, the added red box is not
    kept = new.select(torch.from_numpy(~np.isin(new.ids.numpy(), moved_ids)))
    dr, _ = cKDTree(red.means.numpy()).query(kept.means.numpy())
    assert len(kept) and (dr < 0.03).mean() > 0.95
    assert seen_post[ng + len(moved):].sum() <= len(kept)


def test_an_added_object_is_not_taken_for_a_removed_one_moved(scene, updated):
    # the fixture's round removes a blue box and adds a red one of the same shape nearby
    assert updated.info["moved_objects"] == []          # off by default
    res = update_scene(scene["ref"], scene["frames"], scene["masks"], RELOCATE, next_id=50_000, progress=False)
    assert res.info["moved_objects"] and not any(m["accepted"] for m in res.info["moved_objects"])
