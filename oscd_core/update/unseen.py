"""What the round never saw (issue 11's fading check, and step 6 of `update_scene`).

A round's frames see part of the site; the survey's other views see the rest. At a survey
view, the pixels rendered almost only by reference Gaussians that no frame of the round
sees are the site as the survey left it, and nothing of the round is evidence about them.
New Gaussians that show up there from the survey's viewpoints are depth-ambiguous pieces
of the round's new geometry (seen by the round's frames, placed where no frame can check
them): `unsupported_new` finds them, `update_scene` drops them.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..camera import Camera
from ..gaussians import Gaussians
from ..render import blend_weights, rasterize
from .optimise import changed_region


def unseen_pixels(reference: Gaussians, round_cams: Sequence[Camera], reference_cams: Sequence[Camera],
                  min_weight: float = 1.0 / 255, max_seen: float = 0.05) -> list[np.ndarray]:
    """Per reference view, the pixels (H×W bool) rendered (alpha > 0.5) almost only by
    Gaussians that no round camera sees (their accumulated weight < `max_seen`)."""
    seen = changed_region(reference, round_cams, None, min_weight)   # what the round sees
    out = []
    with torch.no_grad():
        for cam in reference_cams:
            r = rasterize(reference, cam, override_color=seen.float()[:, None], backend="numba")
            out.append(((r.alpha > 0.5) & (r.color[..., 0] < max_seen)).numpy())
    return out


def unsupported_new(g: Gaussians, new: torch.Tensor, reference_cams: Sequence[Camera],
                    unseen: Sequence[np.ndarray], max_weight: float, max_passes: int = 1) -> torch.Tensor:
    """N bool: rows of `new` whose blending weights summed over the `unseen` pixels of the
    reference views exceed `max_weight` (in pixels of full weight), found again without them up
    to `max_passes` times: what a dropped row hid is seen once it is gone, so the pieces layered
    behind it are found by the next pass (a pass renders only the views where rows were dropped)."""
    keep = torch.ones(len(g), dtype=torch.bool)
    todo = [k for k, u in enumerate(unseen) if u.any()]
    per_view: dict[int, torch.Tensor] = {}
    for _ in range(max_passes):
        idx = torch.nonzero(keep).squeeze(1)
        sub = g.select(idx)
        sub_new = new[idx]
        for k in todo:
            bw = blend_weights(sub, reference_cams[k])
            sel = torch.from_numpy(np.ascontiguousarray(unseen[k]).reshape(-1))[bw.pixel] & sub_new[bw.gaussian]
            per_view[k] = torch.zeros(len(g)).index_add_(0, idx[bw.gaussian[sel]], bw.weight[sel])
        if not per_view:
            break
        drop = keep & new & (torch.stack(list(per_view.values())).sum(0) > max_weight)
        if not drop.any():
            break
        keep &= ~drop
        todo = [k for k, h in per_view.items() if (h[drop] > 0).any()]
    return new & ~keep
