"""Settings of the change-guided scene update (METHOD.md §5), with named presets.

`cpu`: this project's 2-core machines (numba rasteriser, short schedules, our rules:
mask kernels scaled to the working size, new Gaussians trained over the reference's render);
`gpu`: the same rules with the paper's iteration counts on CUDA; `paper`: the official
code's rules (removal by any weight ≥ 1/255 at > 1 changed pixel, every Gaussian's
opacity reset, colours of all Gaussians adapt, no replay, no exposure model, 23-px
kernels at every size, new Gaussians trained over black on I·dilate(M)) at the
`cpu` schedule, so the benchmark compares rules and not budgets.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from ..config import preset_values


class UpdateConfig(BaseModel):
    """Every constant of the update is a named field; presets in `UPDATE_PRESETS`."""

    # --- 1. masks
    dilate_px: int = Field(23, description="ellipse kernel (px) that dilates masks into reconstruction targets")
    erode_px: int = Field(5, description="ellipse kernel (px) that erodes masks for removal decisions (0: none)")
    kernel_side: int = Field(640, description="longer image side at which the two kernels have their stated size; "
                                              "at a smaller working size they shrink in proportion (odd, ≥ 3: "
                                              "23 px at 640 is 13 px at 320 and 7 px at 160); 0: the stated "
                                              "pixels at every size (the official code)")
    # --- 2. new geometry
    max_side: int = Field(320, description="frames are processed at most this large (longer side)")
    triangulate: bool = Field(True, description="seed new Gaussians from XFeat matches inside the dilated masks")
    feature_preset: str = Field("cpu", description="oscd_core.features preset of the XFeat keypoints")
    min_cossim: float = Field(0.82, description="mutual-NN cosine similarity of a match")
    max_reproj_px: float = Field(2.0, description="a triangulated point's max reprojection error")
    min_parallax_deg: float = Field(1.0, description="min angle between the two rays of a triangulated point")
    carve_samples: int = Field(400, description="masked pixels per view sampled by the space-carving fallback")
    carve_depths: int = Field(48, description="depths along each sampled ray tested by the carving fallback")
    carve_min_fraction: float = Field(0.8, description="a carved point lies in the masks of ≥ this share of views seeing it")
    carve_photo: float | None = Field(0.1, gt=0.0, description="carving keeps, per ray, only the depth whose colour "
                                      "the other views inside their masks agree on best (mean absolute difference "
                                      "below this, in [0, 1] colour): the changed surface instead of the masks' "
                                      "visual hull (None: every depth inside the hull, the paper preset; README, "
                                      "session 33)")
    max_new_points: int = Field(4000, description="cap of seed points (subsampled, seeded)")
    learn_new_positions: bool = Field(True, description="new Gaussians' means are trained (the official code "
                                                         "freezes them by accident)")
    new_init_opacity: float = 0.1
    new_init_scale: float = Field(0.5, description="initial size × mean distance to 3 neighbours")
    fill_uncovered: bool = Field(True, description="also model, as new Gaussians, the pixels the reference does not "
                                                   "cover (alpha < uncovered_alpha: what the survey never saw); they "
                                                   "are targets of the new geometry, never removal evidence")
    uncovered_alpha: float = Field(0.5, description="a pixel is uncovered where the reference's alpha is below this")
    uncovered_residual: float = Field(0.1, description="... and the frame differs from the reference's render there "
                                                       "by at least this (mean |I − R| over RGB)")
    # --- 3. selective reconstruction
    selective_iterations: int = Field(600, description="training steps of the new Gaussians alone on I·dilate(M) "
                                                       "(at most; see selective_steps_per_frame)")
    selective_steps_per_frame: int | None = Field(60, description="selective steps per training frame, capped by "
                                                                "selective_iterations (None: always that many). "
                                                                "Few frames of one path constrain the new geometry "
                                                                "little: more steps there fit them and not the site")
    selective_background: Literal["black", "reference"] = Field(
        "reference", description="what the new Gaussians are composited over in the selective reconstruction: "
                             "'black' against I·dilate(M) (the official code), 'reference' = the reference's "
                             "colour-matched render (selective.py)")
    selective_max_gaussians: int = Field(20_000, description="densification cap of the new Gaussians")
    densify_every: int = 50
    densify_from: int = 50
    densify_grad_threshold: float = 2e-4
    lr_means: float = Field(4e-4, description="× scene extent, decays ×0.01 over a phase")
    lambda_dssim: float = 0.2
    # --- 4. removal
    removal_rule: Literal["ours", "paper"] = "ours"
    removal_min_weight: float = Field(1.0 / 255, description="a blending weight counts as a contribution above this")
    paper_min_pixels: int = Field(2, description="paper rule: removed at ≥ this many changed pixels (official: > 1)")
    dominant_fraction: float = Field(0.5, description="ours: a Gaussian is front-most at a pixel when the weight "
                                                      "accumulated before it is below this")
    depth_tolerance: float = Field(0.05, description="ours: relative depth margin; behind the new surface by "
                                                     "more than this = hidden, kept")
    new_alpha_min: float = Field(0.5, description="ours: a pixel's new surface counts where the new Gaussians' alpha exceeds this")
    min_views: int = Field(2, description="ours: removal needs votes from at least this many views")
    min_view_fraction: float = Field(0.3, description="ours: ... and from this share of the views that see it")
    min_pixels_per_view: int = Field(2, description="ours: front-most changed pixels that make one view's vote")
    rim_view_fraction: float = Field(0.7, description="ours: share of voting views at the un-eroded masks that "
                                                      "removes a Gaussian at a mask's rim")
    remnant_neighbours: int = Field(8, description="ours: neighbours that decide a never-front-most Gaussian's fate")
    remnant_fraction: float = Field(0.5, description="ours: ... removed when this share of them is removed")
    remnant_passes: int = Field(3, description="ours: rounds of the remnant rule (0: off)")
    # --- 5. restricted global optimisation
    global_iterations: int = Field(300, description="steps of the merged scene on all training frames (at most; "
                                                    "see global_steps_per_frame)")
    global_steps_per_frame: int | None = Field(20, description="global steps per training frame, capped by "
                                                             "global_iterations (None: always that many)")
    active_min_weight: float = Field(1.0 / 255, description="a Gaussian with this weight at a dilated changed "
                                                            "pixel in any view is 'in the changed region'")
    freeze_unchanged: bool = Field(True, description="Gaussians outside the changed region keep their geometry "
                                                     "bit for bit (False: the official code trains every Gaussian)")
    relocate_moved: bool = Field(False, description="step 4b (relocate.py): a cluster of removed reference Gaussians "
                                 "that fits what the round rebuilt by a turn and a level shift replaces it, moved, so "
                                 "a moved object keeps its surveyed shape instead of being rebuilt from one path. Off "
                                 "in every preset: on three 3-round dev campaigns it found the moves (within 1–3° and "
                                 "a few mm) but moved round 3 by −0.001 to +0.004 F1 and its stale rate by 0 to "
                                 "−0.06 points, and one round's held-out PSNR by −1.2 dB (README, session 16)")
    relocate_min_gaussians: int = Field(200, ge=1, description="moved objects: the smallest cluster considered")
    relocate_link: float = Field(1.5, gt=0.0, description="moved objects: clusters link Gaussians within this many "
                                 "times the reference's typical spacing (median 4th-neighbour distance)")
    relocate_max_shift: float = Field(4.0, gt=0.0, description="moved objects: the largest shift of the object's "
                                      "centroid, in object radii (RMS distance of its Gaussians to their centroid): "
                                      "farther, a removed object and a similar one added are more likely than a "
                                      "move (dev outdoor s15: a crate removed and a stack of crates added 3.1 m "
                                      "away, 10 radii, explained 0.84)")
    relocate_colour_scale: float = Field(0.1, gt=0.0, description="moved objects: in the rigid fit a colour "
                                         "difference of this much counts as far as one link distance")
    relocate_fit_points: int = Field(2000, ge=10, description="moved objects: the rigid fit uses at most this many "
                                     "removed Gaussians (and twice as many new ones) per cluster")
    relocate_min_explained: float = Field(0.4, ge=0.0, le=1.0, description="moved objects: the moved cluster "
                                          "must lower the L1 to the round's frames, against the scene without the "
                                          "object there, by at least this share of what the rebuilt object lowers "
                                          "it (the rebuilt one was trained on those frames)")
    relocate_candidates: int = Field(3, ge=1, description="moved objects: rigid fits per removed cluster (lowest "
                                     "RMS first) that the photometric check compares")
    relocate_check_frames: int = Field(6, ge=1, description="moved objects: frames the photometric check renders")
    adapt_color: bool = Field(True, description="Gaussians outside the change may adapt their colour (SH)")
    global_color_unchanged: Literal["visible", "seen", "none"] = Field(
        "seen", description="which Gaussians outside the changed region the global optimisation may recolour "
        "(Adam, after the colour least squares; the round's gain + bias is baked into the same ones): 'visible' = "
        "every one a frame renders, however faintly; 'seen' = those with a blending weight ≥ active_min_weight "
        "at some pixel of some frame (what the fading check calls seen: Adam moves a faint Gaussian's colour as "
        "far as a well-seen one's, and the survey may see it well where the round does not: on the six dev "
        "scenes the fading check fell from 0.10–0.93 to 0.00–0.69 dB, held-out PSNR within the run-to-run "
        "spread, README); 'none' = only the least squares recolours them (the `paper` preset trains every "
        "colour: 'visible')")
    reset_all_opacity: bool = Field(False, description="official code: reset every Gaussian's opacity")
    opacity_reset_at: int = Field(0, description="global step of the one opacity reset (0: none)")
    exposure_model: bool = Field(True, description="a round colour gain + bias (baked into the seen Gaussians at "
                                                   "the end) and a per-image one (exposure flicker, dropped)")
    lr_color: float = Field(2.5e-3, description="learning rate of the SH colour (DC; higher bands ÷ 20) in the "
                                                "global optimisation (3DGS's own: 2.5e-3)")
    color_fit_iterations: int = Field(40, description="conjugate-gradient steps of the kept Gaussians' colour least "
                                                       "squares to the round's images outside the changes, before "
                                                       "the rest of the update (appearance.fit_colors; 0: none)")
    color_fit_prior: float = Field(0.3, description="colour least squares: λ, in pixels of full weight (a Gaussian "
                                                    "seen by fewer moves less than the fit would)")
    color_fit_anchor_weight: float = Field(1.0, ge=0.0, description="colour least squares: β, the weight of the "
                                           "survey views' pixels that no frame of the round sees, held at the "
                                           "reference's render (appearance.fit_colors; needs the reference "
                                           "cameras; 0: off)")
    lr_exposure: float = Field(1e-3, description="learning rate of the per-image gain + bias")
    lr_round_lighting: float = Field(1e-2, description="learning rate of the round's (and replay's) gain + bias")
    replay_every: int = Field(4, description="every k-th global step also replays a reference view (0: no replay)")
    replay_weight: float = Field(0.5, description="weight of the replay loss")
    replay_active_alpha: float = Field(0.05, description="replay ignores pixels where changed-region Gaussians exceed this alpha")
    unseen_max_weight: float = Field(0.5, ge=0.0, description="after the global step, new Gaussians whose "
                                     "blending weights at the survey views' pixels that no frame of the round sees "
                                     "sum above this (pixels of full weight) are dropped: nothing of the round "
                                     "supports them there (unseen.unsupported_new; needs the reference cameras; "
                                     "0: off)")
    unseen_passes: int = Field(20, ge=1, description="passes of that check: each finds, without the rows dropped "
                               "before, what they hid (layers of depth-ambiguous pieces, one behind the other). "
                               "1: one pass (until session 35: fading on dev s12 0.293 dB, s13 0.148; README)")
    # --- runtime
    sh_degree: int | None = Field(None, description="SH degree of the result (None: the reference's)")
    backend: str = "numba"
    device: str = "cpu"
    seed: int = 0

    def schedule(self, n_frames: int) -> "UpdateConfig":
        """This config with the selective and global step counts of a round of `n_frames`
        training frames (per-frame budgets capped by the iteration fields)."""
        def steps(cap: int, per_frame: int | None) -> int:
            return cap if per_frame is None else min(cap, per_frame * max(1, n_frames))

        return self.model_copy(update={
            "selective_iterations": steps(self.selective_iterations, self.selective_steps_per_frame),
            "global_iterations": steps(self.global_iterations, self.global_steps_per_frame),
            "selective_steps_per_frame": None, "global_steps_per_frame": None})

    @classmethod
    def preset(cls, name: str, **overrides) -> "UpdateConfig":
        return cls(**{**preset_values(UPDATE_PRESETS, name, "update"), **overrides})


UPDATE_PRESETS: dict[str, dict] = {
    # 2-core CPU: 320-px frames, 60 selective + 20 global steps per training frame (at most 600 + 300), our rules
    "cpu": {},
    # data-centre GPU: full-size frames, the paper's budget, our rules
    "gpu": {"max_side": 1008, "selective_iterations": 3000, "global_iterations": 1000, "carve_samples": 2000,
            "selective_steps_per_frame": None, "global_steps_per_frame": None,
            "max_new_points": 20_000, "selective_max_gaussians": 200_000, "opacity_reset_at": 500,
            "densify_every": 100, "densify_from": 100, "feature_preset": "gpu", "backend": "gsplat",
            "device": "cuda"},
    # the official code's rules at the `cpu` schedule (the benchmark's method (c))
    "paper": {"removal_rule": "paper", "erode_px": 0, "kernel_side": 0, "selective_background": "black", "freeze_unchanged": False, "reset_all_opacity": True, "opacity_reset_at": 50,
              "exposure_model": False, "replay_every": 0, "color_fit_iterations": 0, "fill_uncovered": False,
              "unseen_max_weight": 0.0, "global_color_unchanged": "visible",
              "learn_new_positions": False, "carve_photo": None},
}
