"""Screen: rules on what refinement adds beyond the online masks. One online round per scene (GT
poses, the `cpu` preset), its preset refinement; the refined masks rebuilt as online ∪ (what the
refined state's mask adds, kept by the rule), then completed to whole segments as the preset does.
Rules: `add_cue>t`, only where the frame's own cue C exceeds t; `detached`, only connected regions
of the additions that do not touch the online mask (new finds, not a grown rim); `within_r`, only
additions within r px of the online mask (a grown rim, no new finds). F1 of the online masks, the
preset's refined masks and each rule.

    python refine_add_screen.py OUT.json SCENE[:CACHE_ROOT] ...
"""
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2027-01-03/scripts"))
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy import ndimage  # noqa: E402
from fill_screen import each_round  # noqa: E402

from oscd_core.change.online import refine  # noqa: E402
from oscd_core.eval.detect import scores  # noqa: E402

CUTS = (0.0, 0.5, 0.7, 0.8, 0.9, 1.0, 1.2)


def main():
    out = Path(sys.argv[1])
    t0 = time.time()
    for key, rows, su, det, on in each_round(out, sys.argv[2:]):
        st, gt = det.state, su["gt"]
        preset = refine(st, progress=None)
        kept = st.kept_online_masks()
        state_masks, cues, labels = {}, {}, {}
        for i, v in enumerate(st.views):
            state_masks[v.name] = st.mask(i)
            cues[v.name] = v.cue.reshape(v.height, v.width).numpy()
            labels[v.name] = st._labels(i)
        row = {"online": scores(on, gt)["f1"], "refined": scores(preset, gt)["f1"]}
        for t in CUTS:
            masks = {n: kept[n] | (state_masks[n] & (cues[n] > t)) for n in state_masks}
            row[f"add_cue>{t}"] = scores(st._whole_segments(masks, labels), gt)["f1"]
        detached = {}
        for n, m in state_masks.items():
            add = m & ~kept[n]
            lab, k = ndimage.label(add)
            touch = np.unique(lab[ndimage.binary_dilation(kept[n]) & add])
            detached[n] = kept[n] | (add & ~np.isin(lab, touch[touch > 0]))
        row["detached"] = scores(st._whole_segments(detached, labels), gt)["f1"]
        for r in (2, 5):
            near = {n: kept[n] | (m & ndimage.binary_dilation(kept[n], iterations=r)) for n, m in state_masks.items()}
            row[f"within_{r}"] = scores(st._whole_segments(near, labels), gt)["f1"]
        rows[key] = row
        print(key, f"{time.time() - t0:.0f}s in all", {k: round(v, 4) for k, v in row.items()}, flush=True)


if __name__ == "__main__":
    main()
