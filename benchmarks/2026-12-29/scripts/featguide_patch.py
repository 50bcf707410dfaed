"""The screen's version of the refitted C_feat, patched into the online loop's `compute_cues`: the
upsampled feature cue guided-filtered (`snap.guided_filter`, exact, the frame and the render as a
6-channel guide, radius R px, eps E) before C is formed. Screened at 5545d66, before
`cues.feature_guide_radius` (47a6388) made it the default; on later code it would filter twice."""
import torch
import oscd_core.change.online as online
import oscd_core.change.cues as cues
from oscd_core.change.snap import guided_filter


def install(radius: int, eps: float) -> None:
    compute = cues.compute_cues

    def patched(inference, rendered, config=None, *a, **k):
        c = compute(inference, rendered, config, *a, **k)
        if radius <= 0 or c.pixel.shape[0] <= 10:    # the warm-up's tiny frame
            return c
        cfg = config or cues.CueConfig()
        im, re = cues._to_chw(inference)[0], cues._to_chw(rendered)[0]
        f = guided_filter(torch.cat([im, re], 0).double(), c.feature.double(), radius, eps).float().clamp(0, 1)
        comb = c.pixel + cfg.feature_weight * (f if c.colour is None else torch.maximum(f, c.colour))
        return cues.ChangeCues(c.pixel, f, comb, c.ssim, c.colour)

    online.compute_cues = patched
