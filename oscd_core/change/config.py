"""Settings of online change detection (METHOD.md §3, §4, §7), with named presets.

Every constant of the paper or its official code is a named field here: the cue
weights and SSIM window (§3), the change-value mapping, L_SSF, the Adam steps per
frame and the past-frame sampling bias (§4), the refinement/offline budgets, and
the baselines' thresholds (§7). Presets state their resolved values: `cpu` (the
default; 2-core machine), `gpu` (paper resolution, XFeat on CUDA), `paper` (the
paper's exact cues, mask rule and refinement budget on the CPU). Overrides: `ChangeConfig.preset(name, {"cues.x": v})`.
"""

from __future__ import annotations

from typing import Any, Literal, Mapping

from pydantic import BaseModel, Field, model_validator

from ..config import apply_overrides, preset_values
from ..pose import PoseConfig


class CueConfig(BaseModel):
    """Change cues C = C_pix + max(C_feat, C_col) (METHOD.md §3; the paper: C_pix + C_feat)."""

    pixel_cue: Literal["texture", "invariant", "structure", "l1_dssim"] = Field(
        "texture", description="C_pix: 'l1_dssim' = the paper's 0.8·L1 + 0.2·(1 − SSIM); 'structure' = 1 − the "
        "SSIM structure term σ_xy/(σ_x σ_y), unchanged by a local gain (shadow, exposure); 'invariant' = "
        "structure + chroma_weight·|chromaticity difference|, which also sees a repaint of a flat surface; "
        "'texture' = the windowed texture residual of the log-ratio image (a shadow edge is a step in it, kept "
        "by a 3×3 median; new texture is not) + chroma_weight·|chromaticity difference| (chosen by dev-suite "
        "measurements, see README)")
    chroma_weight: float = Field(2.0, description="weight of the chromaticity term of the 'invariant' and "
                                 "'texture' pixel cues")
    texture_sigma: float = Field(0.7, description="'texture': Gaussian pre-smoothing (px) of frame and render, so "
                                 "the render's missing fine detail does not count as new texture")
    texture_eps: float = Field(0.05, description="'texture': log(I + eps) damps dark pixels")
    pixel_quantile: float = Field(0.98, gt=0.5, le=1.0, description="C_pix is min–max normalised with this "
                                  "quantile as its max (clipped to [0, 1]), so a handful of extreme pixels do not "
                                  "set the scale; 1 = plain min–max (the paper)")
    pixel_floor: float = Field(0.3, ge=0.0, description="the normaliser's range (quantile − min) is at least this, "
                               "in raw C_pix units, so a frame without changes keeps a low cue instead of having "
                               "its noise stretched to [0, 1]; 0 = off (the paper). 0.3 suits 'texture' (dev suite: "
                               "change frames 0.17–1.9, median 0.43; change-free frames 0.14–0.16); set 0 with "
                               "another pixel_cue")
    l1_weight: float = Field(0.8, description="weight of the mean-over-channels L1 term of C_pix")
    dssim_weight: float = Field(0.2, description="weight of the (1 - SSIM) term of C_pix")
    ssim_window: int = Field(11, description="SSIM Gaussian window size (px)")
    ssim_sigma: float = Field(1.5, description="SSIM Gaussian window sigma (px); kornia's fixed value")
    feature_floor: float = Field(7.0, ge=0.0, description="C_feat's min–max range is at least this, in raw "
                                 "Σ_d|f_inf − f_ren| units, so shadows and lighting that shift the features a "
                                 "little are not stretched to [0, 1] in a change-free frame; 0 = off (the paper). "
                                 "7 suits 'xfeat' at feature_upsample 2 with the 'texture' cue (dev suite: change "
                                 "frames reach 6.4–9.5, change-free frames 4.8–7.3); set 0 with 'sam2'")
    feature_relight_sigma: float = Field(8.0, ge=0.0, description="C_feat compares the render's features with "
                                         "those of the frame relit to the render's local brightness (one gain "
                                         "for all channels from the luminance ratio blurred by a Gaussian of "
                                         "this σ, px of the processed frame). Shadows, a moved light and "
                                         "exposure are such a gain; the features saw them as change, and the "
                                         "fusion spread them. In px, not a share of the frame: a σ near "
                                         "XFeat's cells relights changes away too (4 px cost the 160-px test "
                                         "site 0.11 online F1; README, issue 13, session 17). 0 = off (the paper)")
    feature_guide_radius: int = Field(16, ge=0, description="C_feat is refitted to the edges of the frame "
                                      "and the render (the guided filter of `snap`, both images as a 6-channel "
                                      "guide) over windows of this radius, px of the processed frame, before C is "
                                      "formed. XFeat's map is at a quarter of the frame's resolution, so C_feat "
                                      "spills 10-20 px past a changed object onto the ground beside it, and the "
                                      "fusion spread the spill (dev s15: refined below online). Where the "
                                      "images are flat the filter smooths the cue over the window instead. In "
                                      "px, as feature_relight_sigma: the spill is a matter of XFeat's cells. "
                                      "GT poses, with the online threshold 0.465: dev online / refined 0.793 / "
                                      "0.808 → 0.791 / 0.809, real 0.961 / 0.961 → 0.961 / 0.961, change-free "
                                      "dev rounds 0.39 / 0.29 % → 0.25 / 0.05 % flagged online, s15 refined "
                                      "0.877 → 0.900. 0 = off (the paper; README, issue 13, session 29)")
    feature_guide_eps: float = Field(1e-3, gt=0.0, description="the guided filter's regulariser (colours in "
                                     "[0, 1]): larger follows only stronger edges")
    feature_guide_subsample: int = Field(4, ge=1, description="the filter's window statistics on images shrunk "
                                         "this many times (the fast guided filter; C_feat itself comes from a "
                                         "quarter-resolution grid): about 5 ms a 320x240 frame at 4, 22 at 2, 53 "
                                         "exact (1); 2 and 4 scored alike (README, session 29)")
    colour_floor: float = Field(0.3, ge=0.0, description="the colour cue C_col: the windowed chromaticity "
                                "difference (the chroma term of C_pix) min–max normalised like C_pix, over a range "
                                "of at least this, in raw Σ_c|Δ chromaticity| units. C = C_pix + feature_weight·"
                                "max(C_feat, C_col): the dense features see the relit frame's luminance, so a repaint "
                                "that keeps the brightness had only C_pix and stayed below the masks' threshold "
                                "(real lund_s1: recall 0.47–0.66 of its repaint). A shadow or exposure change keeps "
                                "the chromaticity. 0.5 was chosen on the frame as captured (README, issue 13, session "
                                "26); with `colour_match` 'gain', 0.3 (0.2 flagged 2.2 % of the tests' distractor-only "
                                "round after refinement; README, session 38). 0 = off (the paper)")
    colour_match: Literal["none", "gain"] = Field("gain", description="the chromaticity terms (C_col, C_pix's) "
                                                  "compare the render with the frame taken to its white balance: one "
                                                  "gain per channel, the median over the frame of render / frame "
                                                  "(`cues.matched_gains`). A round's white balance moves every pixel's "
                                                  "chromaticity, a repaint one object's. GT poses, 17 scenes, with "
                                                  "colour_floor 0.3: online / refined F1 dev +0.008 / +0.013, real "
                                                  "+0.0005, held-out −0.0007 / −0.0012, resurveyed +0.013 / +0.002; the "
                                                  "change-free held-out s26 0.86 → 0.11 % flagged (README, session 38). "
                                                  "'none': the frame as captured (the paper)")
    feature_texture_gate: float = Field(0.0, ge=0.0, description="C_feat is scaled by min(1, C_pix / this) "
                                        "before C is formed (0: off, the paper). A shadow that an added object "
                                        "casts keeps the ground's texture (C_pix low) and its chromaticity (C_col "
                                        "low), but the dense features still see it after the relighting (dev "
                                        "s15's refined false positives: C_pix 0.24, C_col 0.08, C_feat 0.61 at "
                                        "the median, as high as its true changes' 0.59). Off in every preset: "
                                        "a repaint that darkens a surface and keeps its texture and hue is a "
                                        "shadow to every local cue. GT poses, 17 scenes, gate 0.5 where the frame "
                                        "is below 0.6 of the render: dev s15 online / refined +0.007 / +0.010, "
                                        "held-out s26 +0.013 / +0.013, the resurveyed s11 round 2 −0.022 / "
                                        "−0.011, the means within ±0.002 elsewhere (README, session 36)")
    feature_gate_max_ratio: float = Field(0.0, ge=0.0, description="the texture gate applies only where the "
                                          "frame's local luminance (11×11 Gaussian window) is below this share "
                                          "of the render's: a shadow darkens (0: everywhere; that cost the dev "
                                          "mean 0.07 online F1)")
    feature_gate_region: Literal["all", "unsegmented"] = Field(
        "all", description="where the texture gate applies: 'all' pixels, or 'unsegmented': only at pixels of "
        "no object segment of R_ref (`fusion.segment_*`; the ground, walls and façades, where a cast shadow "
        "falls, while a repaint changes an object; 'all' when `fusion.segment_fill` is off). GT poses, 17 "
        "scenes, gate 0.3 below 0.8: the resurveyed s11 round 2 online −0.034 → −0.020 against the preset; dev, "
        "real and held-out means +0.0005, +0.0002, +0.0017 (README, session 37)")
    feature: str = Field("xfeat", description="dense feature plug-in: 'xfeat', 'sam2' or 'none'")
    feature_weight: float = Field(1.0, description="C = C_pix + feature_weight * max(C_feat, C_col) (paper: 1)")
    feature_max_side: int = Field(640, description="images are fed to the feature extractor at most this large")
    feature_upsample: float = Field(2.0, description="xfeat: frame and render are enlarged by this factor before "
                                    "the extractor (XFeat's map is 1/8 of its input: 2 gives a 1/4-resolution cue)")
    sam2_model: str = Field("facebook/sam2.1-hiera-tiny",
                            description="SAM2 weights: a local folder or a HuggingFace id already in the cache")
    sam2_input_size: int = Field(1024, description="square SAM2 input; aspect kept, zero-padded")
    sam2_level: int = Field(-1, description="index into get_image_embeddings' levels (-1: the 256x64x64 one)")
    eps: float = Field(1e-8, description="min-max normalisation epsilon")
    device: Literal["cpu", "cuda"] = Field("cpu", description="where the dense feature extractor (XFeat/SAM2) runs")

    def pixel_normaliser(self) -> tuple[float, float]:
        """(quantile, floor) of C_pix's normalisation."""
        return self.pixel_quantile, self.pixel_floor

    def feature_range_floor(self) -> float:
        """The floor of C_feat's normalisation."""
        return self.feature_floor


class FusionConfig(BaseModel):
    """Change representation, L_SSF and the online/refine/offline optimisation (METHOD.md §4)."""

    value_offset: float = Field(0.5, description="c = max(0, value_offset + value_scale * d)")
    value_scale: float = Field(0.28209479177387814, description="SH C0 = 0.2821 (official code)")
    project_values: bool = Field(False, description="after every Adam step d is projected so that offset + "
                                 "scale·d ≥ 0 (projected Adam on c ≥ 0). Without it (the official code, the "
                                 "paper preset) a Gaussian whose value fell below 0 gets no gradient again (the "
                                 "max's), so it can never be flagged again, whatever later views say: on the "
                                 "1000-frame dev s11 round 90 % of the seen Gaussians ended there, online / "
                                 "refined F1 0.769 / 0.785 against 0.831 / 0.837 with the projection. On s15's 1000-"
                                 "frame round it loses: 0.831 / 0.832 → 0.809 / 0.798. 25-frame rounds and the real "
                                 "sites move within ±0.01 (README). The cpu/gpu presets use it")
    value_sh_degree: int = Field(0, ge=0, le=1, description="0: one change value per Gaussian (the paper). 1: "
                                 "the value also varies with the viewing direction, c_v = offset + scale·d₀ + "
                                 "value_sh_scale·Y₁·(dir_v·d₁…₃), dir_v the unit vector from the Gaussian to view v's "
                                 "camera (a degree-1 SH lobe; d is then N×4). R_change keeps R_ref's geometry, so an "
                                 "added object's change lands on the surface behind it, a different patch in every "
                                 "view: with one value, views from elsewhere see that patch beside the object as a "
                                 "changed halo; with the lobe it is changed only from the directions the object "
                                 "blocks. The cpu/gpu presets use it: the 1000-frame dev s15 round online / refined "
                                 "F1 0.865 / 0.861 → 0.879 / 0.882, the real sites online +0.012, the 25-frame dev "
                                 "rounds +0.004 / −0.002 (GT poses; README, issue 13, session 23)")
    value_sh_scale: float = Field(0.5, gt=0.0, description="value_sh_degree 1: the lobe's weight against the "
                                  "constant term (Adam steps every coefficient by about lr, so this is how fast the "
                                  "value may turn with the direction)")
    max_value: float | None = Field(None, gt=0.0, description="after every Adam step d is projected so that "
                                    "c ≤ this (None: no ceiling, the official code). m is clamped to [0, 1], so a "
                                    "c far above 1 says nothing more, but a Gaussian pushed there takes as many "
                                    "steps to come back when later views see it unchanged. The cpu/gpu presets "
                                    "use 1: the 1000-frame dev s15 round 0.815 / 0.805 → 0.824 / 0.816 online / "
                                    "refined, s11's 0.829 / 0.835 → 0.828 / 0.837; 25-frame rounds and the real "
                                    "sites within ±0.004 (README)")
    mask_threshold: float = Field(0.5, description="binary mask: m > mask_threshold (refined and offline masks; "
                                  "online ones too unless online_mask_threshold is set)")
    online_mask_threshold: float | None = Field(None, gt=0.0, lt=1.0, description="the threshold of the masks a "
                                                "frame gets online (None: mask_threshold). At that frame m holds "
                                                "only the views so far, each fused for n_iter steps; refinement "
                                                "sees them all and keeps mask_threshold. The cpu/gpu presets use "
                                                "0.465 (session 29, with the refitted C_feat, "
                                                "cues.feature_guide_radius: 0.46 flagged 1.99 % of the tests' "
                                                "distractor-only round, bound 2 %; session 28 chose 0.475 without "
                                                "it: GT poses, online dev 0.780 → 0.793, real 0.959 → 0.961 "
                                                "against 0.5; 0.45 flagged 2.5 % of that round; README, issue 13)")
    mask_rule: Literal["fused", "fused_cue"] = Field(
        "fused", description="'fused' = the method's m > mask_threshold (the paper); 'fused_cue' = "
        "(1 − cue_weight)·m + cue_weight·C/2 > mask_threshold: the multi-view change map blended with the frame's "
        "own cue C ∈ [0, 2]. R_change keeps R_ref's geometry, so an added object can only be attributed to the "
        "surface behind it, which differs per view: its frame's own cue carries that view-dependent evidence, the "
        "fused map the multi-view consistency")
    cue_weight: float = Field(0.5, ge=0.0, le=1.0, description="'fused_cue': weight of the frame's own cue C/2 "
                              "(0: the fused map alone; 1: the pairwise cue alone)")
    support_views: int = Field(0, ge=0, description="'fused_cue': the fused map is trusted in proportion to how "
                               "many views have seen the Gaussians behind a pixel: with s = the pixel's share of "
                               "weight from Gaussians seen (≥ 1 px of weight) by at least this many views (a "
                               "Gaussian seen by fewer counts views/this), the frame's cue weight is "
                               "1 − (1 − cue_weight)·s, so a pixel few views constrain is judged by its own cue (0: "
                               "off, every preset). With 4: real sites (4-frame rounds) +0.011 online F1, dev "
                               "−0.002, refined unchanged, but the tests' 6-frame distractor round 2.2 → 2.5 % "
                               "flagged (README)")
    alpha_floor: float = Field(1.0, gt=0.0, le=1.0, description="masks read m / max(α, alpha_floor), α = R_ref's "
                               "accumulated opacity (the row sum of W_view): the changed share of the pixel's "
                               "reference mass. m = W·c averages the change values with blending weights that sum "
                               "to α, so where the survey's opacity is partial (real captures: α ≈ 0.4–0.9 at "
                               "missed changes of lund_door) m stays below what the fusion says of the Gaussians "
                               "(1: m as is, every preset). With 0.5: real sites +0.017 online F1, dev +0.001, but "
                               "change-free rounds flag more (dev s11 1.06 → 1.15 %, the tests' tiny round 2.2 → "
                               "2.4 %), so it stays off (README)")
    min_reference_alpha: float = Field(0.0, ge=0.0, le=1.0, description="pixels where R_ref's accumulated "
                                       "opacity (the row sum of W_view) is below this are outside what the survey "
                                       "saw: a trained 3DGS covers every surveyed pixel, so the frame's content "
                                       "there cannot be compared with anything; such pixels are never flagged "
                                       "(0: off, the paper). The cpu/gpu presets use 0.2: on the dev suite "
                                       "+0.017 mean online F1, the real sites unchanged (0.3 and more cost F1 "
                                       "there), README")
    support_cue: float = Field(0.0, ge=0.0, le=2.0, description="a connected region of a mask is kept only "
                               "where at least `support_share` of the frame's pixels inside it have the frame's "
                               "own cue C above this (0: off, the paper). The fused map may extend a change to "
                               "weak-cue pixels around the frame's own evidence, but not create a region that no "
                               "pixel of the frame supports: after refinement a Gaussian whose views' mean cue "
                               "exceeds L_SSF's balance point (about 0.85) climbs to c = 1 however weak each "
                               "view's evidence is. The cpu/gpu presets use 0.9 (README)")
    support_share: float = Field(2.6e-4, ge=0.0, le=1.0, description="see `support_cue`: the supporting "
                                 "pixels a region needs, as a share of the frame's pixels (2.6e-4: 20 pixels "
                                 "at 320x240)")
    snap_radius: float = Field(0.0, ge=0.0, le=0.2, description="the masks' boundaries are snapped to the edges "
                               "of the frame and the render (`snap.snap_mask`: a guided filter of the mask with both "
                               "as its guide) in windows of this radius, as a share of the frame's longer side (0: "
                               "off, the paper). The cues are smooth (an 11×11 window, C_feat at a quarter of the "
                               "resolution), so a thresholded mask's outline lies a few pixels off the object's. "
                               "The cpu/gpu presets use 0.02 (6 px at 320): on the dev and real suites +0.001 to "
                               "+0.026 F1 per scene, online and refined (README)")
    segment_fill: float | None = Field(None, gt=0.0, le=1.0, description="object-level completion "
                                       "(`change.segments`): a segment of R_ref (its Gaussians off the floor, "
                                       "linked at `segment_link` × their spacing) whose pixels the round's masks "
                                       "flag at least this share of, over its views so far, is flagged whole "
                                       "(None: off, the paper). A moved object over its own old place or a "
                                       "repaint that keeps the texture changed whole, but the cues see only part "
                                       "of it. The cpu/gpu presets use 0.4 (README, session 34)")
    segment_link: float = Field(1.5, gt=0.0, description="segments: single linkage at this many × the "
                                "reference Gaussians' typical spacing")
    segment_isolation_link: float | None = Field(3.0, gt=0.0, description="segments: a segment must also lie in "
                                                 "a segment at this longer link (None: no check). Alone, the short "
                                                 "link splits real façades into parts that an added object in front "
                                                 "half covers, and a long one joins neighbouring objects (README)")
    segment_min_gaussians: int = Field(50, ge=1, description="segments: the smallest component that is one")
    segment_max_share: float = Field(0.1, gt=0.0, le=1.0, description="segments: the largest component that "
                                     "is one, as a share of R_ref's Gaussians (larger: walls, façades)")
    segment_min_weight: float = Field(0.25, gt=0.0, le=1.0, description="segments: a pixel belongs to the "
                                      "segment of its dominant Gaussian where that Gaussian's blending weight is at "
                                      "least this")
    snap_eps: float = Field(1e-4, gt=0.0, description="the guided filter's regulariser (colours in [0, 1]): "
                            "smaller follows weaker edges")
    regulariser: bool = Field(True, description="the log(1 + mean(M)^2) term of L_SSF (False: paper's ablation)")
    regulariser_weight: float = Field(1.0, gt=0.0, description="λ of that term, λ·log(1 + mean(M)^2) (1: the "
                                      "paper). Per pixel the data term pushes m up by C and the regulariser down "
                                      "by λ·2·mean(M)/(1 + mean(M)^2), about 0.8·λ at the sparse changes of a "
                                      "round: a Gaussian whose views' mean cue exceeds that balance point climbs "
                                      "to c = 1 however weak each view's evidence is. 1 in every preset: on GT poses "
                                      "0.95 gains indoors (dev s11 online +0.030, the resurveyed s11 rounds +0.073) "
                                      "and loses on the outdoor 360° scenes (s15 refined −0.015, s26 −0.018), 1.05 "
                                      "and 1.2 lose on the means (README, session 36)")
    n_iter: int = Field(16, description="Adam steps per incoming frame (paper: 16; speed/accuracy knob)")
    current_frame_prob: float = Field(1 / 3, description="probability that a step uses the current frame")
    lr: float = Field(0.01, description="Adam learning rate of d; not fixed by the paper: chosen by an lr sweep "
                      "(0.0025, 0.005, 0.01, 0.02, 0.05) on dev scene bench_indoor_ff_s11 and the tiny site")
    decay_views: int = Field(0, ge=0, description="each Gaussian's own step size: once more than this many views "
                             "have seen it (≥ 1 px of weight each, `ChangeState.view_support`), it steps "
                             "lr·(decay_views / n)^decay_power, n its views so far, so that over a long round its "
                             "value settles on the evidence of its views instead of being pushed further by every "
                             "frame's steps (0: off, the paper's constant lr). The cpu/gpu presets use 25 with power "
                             "1, so rounds of at most 25 frames fuse as before: the 1000-frame dev s15 round online "
                             "/ refined 0.878 / 0.867 → 0.889 / 0.884 (its 25-frame round 0.901 / 0.898), 300-frame "
                             "s13 +0.006 / +0.002, s11 +0.001 / −0.008 (README, session 30)")
    decay_power: float = Field(1.0, gt=0.0, le=1.0, description="see `decay_views` (1: a running mean's 1/n; "
                               "0.5 gave the 1000-frame round 0.883 / 0.872)")
    beta1: float = 0.9
    beta2: float = 0.999
    adam_eps: float = Field(1e-15, description="Adam epsilon (3DGS)")
    refine_steps: int | None = Field(None, description="post-refinement: extra steps over all frames (a fixed "
                                     "budget; None: refine_steps_per_view × the round's views)")
    refine_steps_per_view: int = Field(25, ge=0, description="refinement budget per view when refine_steps is None. "
                                       "Every step moves d by about lr (Adam), so a Gaussian with a net positive "
                                       "gradient keeps climbing: a budget that does not grow with the views "
                                       "(3000 steps for 4 photos) spreads changes over whole Gaussians and "
                                       "surfaces; measured on the dev and real suites (README). The cpu/gpu "
                                       "presets use 10 (from 25): refined F1 on GT poses +0.001 on the dev mean, "
                                       "+0.002 on the real mean, within ±0.004 on three long rounds, in 40 % of "
                                       "the steps (the 1000-frame round's refinement 75 s instead of 133 s); but "
                                       "that round's refined F1 was then 0.026 below its 25-frame round's (README, "
                                       "session 27; 0.014 with `decay_views`, session 30)")
    refine_keeps_online: bool = Field(False, description="refined masks are the refined state's masks united "
                                      "with each frame's online mask: refinement adds what early frames missed, "
                                      "but does not unflag what a frame's own fusion flagged (most pixels it "
                                      "unflags are changed: on dev s13 6,536 of 7,948, s11 1,933 of 2,294). "
                                      "The cpu/gpu presets use it: refined F1 +0.003 on the mean of the dev and "
                                      "real suites, 8 of 9 scenes up, s14 −0.001 (GT poses; README, session 25)")
    refine_lobe: bool = Field(True, description="post-refinement keeps the direction lobe (value_sh_degree 1); "
                              "False: it fits one value per Gaussian, from the online state's constant term (the "
                              "lobe serves the online masks, where each Gaussian has been seen from the directions "
                              "so far). The cpu/gpu presets use False: refined F1 +0.005 on the dev mean and +0.004 "
                              "on the real mean, 7 of 9 scenes up, s14 −0.002, s15 −0.004 (GT poses), but the "
                              "1000-frame s15 round's refined F1 0.879 → 0.852 (README, session 26); keeping the "
                              "lobe where many views see a Gaussian recovers that round but costs 300-frame rounds "
                              "of s11 and s13 0.022 and 0.015 (session 27)")
    offline_steps: int | None = Field(3000, description="offline mode: joint steps over all frames (None: the "
                                      "online round's and its refinement's budget, (n_iter + "
                                      "refine_steps_per_view) × the views)")
    path: Literal["sparse", "autograd"] = Field("sparse", description="sparse blending weights or the rasteriser")
    compiled: bool = Field(True, description="the sparse path's fusion step (`change.step`) and the masks' edge "
                           "snap run as compiled kernels (False: their torch forms, the references the kernels are "
                           "tested against; for benchmarks). Both give the same figures to float rounding")
    min_weight: float = Field(1e-3, description="blending weights below this are dropped from W_view (the "
                              "sparse path's one approximation of the rasteriser). The cpu/gpu presets use 3e-3: "
                              "83 % of the entries at 1e-3 (0.7 % of the weight), so the fusion steps, the "
                              "render's export and a view's bytes shrink by a sixth at the same F1 (dev and real "
                              "suites, README)")
    render_stop: bool = Field(False, description="the online (numba) render stops compositing a pixel once its "
                              "transmittance is below min_weight: every later weight would be dropped from W_view "
                              "anyway (w = α·T < T), so W_view is the same and the render's colour changes by less "
                              "than min_weight × the largest colour; on dev s11 26 % of the kernel's (pixel, Gaussian) visits "
                              "came after that point (on in cpu/gpu, off in paper, which composites to the 3DGS rule)")
    split_min_fraction: float = Field(0.0, ge=0.0, le=0.5, description="online densification in weight space "
                                      "(`change.densify`): once per frame a change Gaussian is split in two when at "
                                      "least this share of its weight mass in the current frame lies on pixels "
                                      "L_SSF pushes up and as much on pixels it pushes down (0: off; METHOD.md §4 "
                                      "freezes the geometry, the paper preset keeps it off)")
    split_min_pixels: float = Field(8.0, ge=0.0, description="densification: a Gaussian's weight mass in the "
                                    "frame (pixels' worth) below which it is not split")
    split_step: int = Field(4, ge=0, description="densification: after this many of a frame's n_iter steps "
                            "(the official code splits at the 5th of 16)")
    split_max_per_frame: int = Field(256, ge=0, description="densification: at most this many splits per frame, "
                                     "the most conflicted Gaussians first")
    split_max_slots: int = Field(0, ge=0, description="densification: at most this many children in a round "
                                 "(0: no limit)")
    seed: int = 0
    hot_views: int = Field(32, ge=0, description="views whose cue and sparse weights stay in RAM (least recently "
                           "used out first); the others are spilled to a scratch folder and read back when drawn, "
                           "so a round's memory does not grow with its length (0: all in RAM)")
    reservoir_views: int = Field(31, ge=0, description="online past-frame draws come from a uniform random sample "
                                 "of at most this many of the round's views (reservoir sampling: at frame k every "
                                 "view is drawn with probability 1/(k+1), as the paper's uniform draw, but the "
                                 "views drawn stay in RAM: hot_views − 1 leaves room for the current one); rounds "
                                 "of at most this many views draw exactly as the paper; 0: uniform over all views")
    refine_block_views: int = Field(31, ge=0, description="refinement and the offline mode visit the views in "
                                    "random blocks of at most this many (steps uniform within a block, in "
                                    "proportion to its size), so a spilled round reads each view once per pass; "
                                    "rounds of at most this many views draw uniformly as before; 0: always uniform")
    scratch_dir: str | None = Field(None, description="where the per-round scratch folders of spilled views go "
                                    "(None: $OSCD_SCRATCH, else the system temporary folder)")

    @model_validator(mode="after")
    def _check_lobe(self) -> "FusionConfig":
        if self.value_sh_degree > 0 and self.split_min_fraction > 0:
            raise ValueError("fusion.value_sh_degree 1 does not combine with online densification "
                             "(fusion.split_min_fraction > 0): set one of them to 0")
        return self

    def online_threshold(self) -> float:
        """The threshold of the masks `commit` gives a frame online."""
        return self.mask_threshold if self.online_mask_threshold is None else self.online_mask_threshold

    def regulariser_strength(self) -> float:
        """λ of L_SSF's regulariser as the loss uses it (0 when the term is off)."""
        return self.regulariser_weight if self.regulariser else 0.0

    def refinement_steps(self, n_views: int) -> int:
        """The post-refinement budget of a round of `n_views` views."""
        return self.refine_steps if self.refine_steps is not None else self.refine_steps_per_view * n_views

    def offline_budget(self, n_views: int) -> int:
        """The offline mode's steps for `n_views` views."""
        return self.offline_steps if self.offline_steps is not None else \
            (self.n_iter + self.refine_steps_per_view) * n_views


class BaselineConfig(BaseModel):
    """Baselines of METHOD.md §7, on the same poses and cues."""

    pairwise_threshold: float = Field(1.0, description="pairwise: changed where C > this (C in [0, 2])")
    mv3dcd_ssim_threshold: float = Field(0.5, description="MV3DCD structure mask: SSIM < this")
    mv3dcd_feature_threshold: float = Field(0.5, description="MV3DCD feature mask: normalised C_feat > this")
    mv3dcd_steps: int = Field(1500, description="MV3DCD: Adam steps fitting the representation to its masks")
    mv3dcd_lr: float = Field(0.01, description="MV3DCD fitting learning rate")
    nearest_threshold: float = Field(1.0, description="nearest-reference: changed where C > this")


class LoopConfig(BaseModel):
    """How the online loop runs its stages (issue 13): pipelined or one frame at a time. The
    results are the same either way (tested, with the same intra-op threads); only the
    throughput differs."""

    sequential: bool = Field(False, description="True: one frame at a time (read, localise, render, cues, "
                             "fusion, mask); False: pipelined, the stages that need only R_ref (localise, render, "
                             "cues; fixed during a round) of the next frames run while this frame is fused")
    workers: int = Field(1, ge=0, description="pipelined: worker threads beside the calling thread (and a reader "
                         "thread that reads the frames). Every thread runs whichever stage of the oldest frame "
                         "in flight is next, the calling thread between fusing frames, so the work spreads over "
                         "the cores whatever each stage costs; 1 fills a 2-core machine")
    threads: int = Field(1, ge=0, description="intra-op threads (torch; numba up to NUMBA_NUM_THREADS; OpenCV's "
                         "pool, serial at 1) of every stage of the online loop, sequential or pipelined: each worker "
                         "and the calling thread while the stream runs (0: the process's). 1 suits a 2-core machine: the workers and the "
                         "calling thread fill the cores, more would oversubscribe them (OpenMP's spinning "
                         "barriers). Masks depend on it (torch's reductions split by thread), not on the loop")
    in_flight: int = Field(3, ge=1, description="pipelined: frames read and waiting beside the one being fused "
                           "(≈ 28 MB each at 320×240). A model of two threads on two cores (README, session 31) "
                           "gives 2 and 3 the same throughput and 1 10–14 % less; more only hold memory")


class ChangeConfig(BaseModel):
    """Everything the online change detector needs."""

    cues: CueConfig = Field(default_factory=CueConfig)
    fusion: FusionConfig = Field(default_factory=FusionConfig)
    baselines: BaselineConfig = Field(default_factory=BaselineConfig)
    pose: PoseConfig = Field(default_factory=PoseConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    max_side: int = Field(0, description="frames are processed at most this large (0: full size)")
    render_backend: Literal["numba", "torch"] = Field(
        "numba", description="rasteriser of the reference renders (CPU): numba (compiled tiles, a declared "
        "dependency) or torch (the reference backend)")
    keep_cues: bool = Field(False, description="return the cue maps with every FrameResult")

    @classmethod
    def preset(cls, name: str, overrides: Mapping[str, Any] | None = None) -> "ChangeConfig":
        """Preset `name` with every value resolved, then `overrides` ({"section.key": value},
        validated by `oscd_core.config.apply_overrides`)."""
        p = preset_values(CHANGE_PRESETS, name, "change-detection")
        pose = PoseConfig.preset(p.pop("pose"))
        cfg = cls(pose=pose, cues=CueConfig(**p.pop("cues", {})), fusion=FusionConfig(**p.pop("fusion", {})), **p)
        return apply_overrides(cfg, overrides)


#: the paper's cues (METHOD.md §3): C_pix = 0.8·L1 + 0.2·(1 − SSIM), XFeat at the frame's
#: own resolution, plain min–max normalisation of both cues, no floors, the frame's features as captured,
#: no colour cue
PAPER_CUES = {"pixel_cue": "l1_dssim", "feature_upsample": 1.0, "pixel_quantile": 1.0, "pixel_floor": 0.0,
              "feature_floor": 0.0, "feature_relight_sigma": 0.0, "feature_guide_radius": 0,
              "colour_floor": 0.0, "colour_match": "none"}
#: the paper's masks and refinement: m > 0.5, a fixed 3000 steps after the round, uniform draws
PAPER_FUSION = {"mask_rule": "fused", "refine_steps": 3000, "offline_steps": 3000, "reservoir_views": 0,
                "refine_block_views": 0}
#: this project's masks and refinement (chosen on the dev and real suites together, README)
OUR_FUSION = {"mask_rule": "fused_cue", "cue_weight": 0.75, "online_mask_threshold": 0.465,
              "refine_steps": None, "refine_steps_per_view": 10, "refine_keeps_online": True, "refine_lobe": False,
              "offline_steps": None, "min_weight": 3e-3, "render_stop": True, "min_reference_alpha": 0.2,
              "project_values": True, "support_cue": 0.9, "max_value": 1.0, "snap_radius": 0.02, "value_sh_degree": 1,
              "decay_views": 25, "decay_power": 1.0, "segment_fill": 0.4}

CHANGE_PRESETS: dict[str, dict] = {
    # 2-core CPU (the default): frames up to 640 px (the 320x240 dev suite at full size), the
    # project's texture cue with its floors, XFeat at 2x on the CPU, sparse fusion
    "cpu": {"pose": "cpu", "max_side": 640, "cues": {"feature_max_side": 1280, "device": "cpu"},
            "fusion": {"path": "sparse", **OUR_FUSION}},
    # GPU host: the paper's resolution class (1008x560), XFeat (pose and cue) on CUDA; the
    # rasteriser and fusion of the online loop stay on the CPU (numba tiles, sparse CSR)
    "gpu": {"pose": "gpu", "max_side": 1008, "cues": {"feature_max_side": 2048, "device": "cuda"},
            "fusion": {"path": "sparse", **OUR_FUSION}},
    # the paper's method on a CPU machine: the `cpu` preset with the paper's exact cues, masks
    # and refinement
    "paper": {"pose": "cpu", "max_side": 640, "cues": {"feature_max_side": 1280, "device": "cpu", **PAPER_CUES},
              "fusion": {"path": "sparse", **PAPER_FUSION}},
}


def resolve_config(config: "ChangeConfig | str | None") -> ChangeConfig:
    if config is None:
        return ChangeConfig.preset("cpu")
    if isinstance(config, str):
        return ChangeConfig.preset(config)
    return config
