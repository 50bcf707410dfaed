"""Diagnostic: do the refined masks' false pixels lie on Gaussians that the views dispute?
Per reference Gaussian and view: its footprint's mean cue mu (the view's cue C averaged with W's
weights, where the view sees it with >= 1 px of weight). A Gaussian is disputed when some view sees
it with mu > HI; at view v a pixel's dissent is the share of its weight from disputed Gaussians that
v itself sees with mu < LO. Prints the dissent quantiles at true and false flagged pixels and at
missed pixels, and the F1 if flagged pixels with dissent > D were dropped.

    python diag_dissent.py SCENE ...
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import refined_round  # noqa: E402

from oscd_core.eval.detect import scores  # noqa: E402


def footprint_cues(st):
    out = []
    for v in st.views:
        W, WT = v.matrices()
        w = torch.mv(WT, torch.ones(v.n_pixels))
        q = torch.mv(WT, v.cue.float())
        out.append((W, w, q / w.clamp_min(1e-6), w >= 1.0))
    return out


def main():
    for scene in sys.argv[1:]:
        r = refined_round(Path(scene))
        st, gt, names = r["state"], r["gt"], r["names"]
        fc = footprint_cues(st)
        for lo, hi in ((0.3, 1.0), (0.5, 1.0), (0.5, 1.4)):
            disputed = torch.zeros(len(st.geometry), dtype=torch.bool)
            for _, _, mu, seen in fc:
                disputed |= seen & (mu > hi)
            d_tp, d_fp, d_fn, masks = [], [], [], {}
            for (W, w, mu, seen), name, v in zip(fc, names, st.views):
                bad = (disputed & seen & (mu < lo)).float()
                alpha = torch.mv(W, torch.ones(W.shape[1])).clamp_min(1e-6)
                dis = (torch.mv(W, bad) / alpha).reshape(v.height, v.width).numpy()
                m, g = r["refined"][name], gt[name].astype(bool)
                d_tp.append(dis[m & g]); d_fp.append(dis[m & ~g]); d_fn.append(dis[~m & g])
                masks[name] = dis
            tp, fp, fn = (np.concatenate(x) for x in (d_tp, d_fp, d_fn))
            q = lambda a: " ".join(f"{x:.2f}" for x in np.quantile(a, [0.5, 0.75, 0.9])) if a.size else "-"  # noqa
            line = f"{Path(scene).name} lo {lo} hi {hi}: disputed {disputed.float().mean():.3f} | dissent q50/75/90 " \
                   f"TP({tp.size}) {q(tp)}  FP({fp.size}) {q(fp)}  FN({fn.size}) {q(fn)} | F1 {scores(r['refined'], gt)['f1']:.4f}"
            for D in (0.3, 0.5, 0.7):
                cut = {n: r["refined"][n] & ~(masks[n] > D) for n in names}
                line += f" cut>{D}: {scores(cut, gt)['f1']:.4f}"
            print(line, flush=True)


if __name__ == "__main__":
    main()
