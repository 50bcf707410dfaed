"""Screen of the direction lobe in refinement: one online round per scene (GT poses, the `cpu`
preset), then its state refined (the preset's budget) three ways: the preset (one value per
Gaussian), the lobe kept on the Gaussians of no object segment (floor, walls, façades: what an added
object hides from some directions only; the objects' own Gaussians one value), the lobe kept on all.

    python lobe_screen.py OUT.json SCENE[:CACHE_ROOT] ...
"""
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2027-01-03/scripts"))
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from fill_screen import each_round  # noqa: E402

import oscd_core.change.fusion as fusion  # noqa: E402
from oscd_core.change.online import refine  # noqa: E402
from oscd_core.eval.detect import scores  # noqa: E402

_step = fusion.fusion_step


def refine_with_lobe_on(st, keep: np.ndarray | None):
    """Refine a fork of `st` keeping the lobe where `keep` (None: nowhere, the preset; all: everywhere)."""
    s = st.fork()
    if keep is None:
        return refine(s, progress=None)
    s.config = s.config.model_copy(update={"refine_lobe": True})
    flat = torch.from_numpy(~keep)
    if flat.any():
        def step(state, i, *a, **k):
            loss = _step(state, i, *a, **k)
            for t in (state.d, state.exp_avg, state.exp_avg_sq):
                t[flat, 1:] = 0.0
            return loss
        for t in (s.d, s.exp_avg, s.exp_avg_sq):
            t[flat, 1:] = 0.0
        fusion.fusion_step = step
    try:
        return refine(s, progress=None)
    finally:
        fusion.fusion_step = _step


def main():
    out = Path(sys.argv[1])
    t0 = time.time()
    for key, rows, su, det, on in each_round(out, sys.argv[2:]):
        st, gt = det.state, su["gt"]
        seg = st.segments
        row = {"online": scores(on, gt)["f1"]}
        for name, keep in (("preset", None), ("lobe_background", seg < 0), ("lobe_all", np.ones(len(seg), bool))):
            ref = refine_with_lobe_on(st, keep)
            row[name] = scores(ref, gt)["f1"]
        rows[key] = row
        print(key, f"{time.time() - t0:.0f}s in all", {k: round(v, 4) for k, v in row.items()}, flush=True)


if __name__ == "__main__":
    main()
