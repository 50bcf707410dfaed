"""Diagnostic: the cue's parts (C_pix, C_feat, C_col, C) at the refined masks' true and false pixels,
misses and true negatives (quartiles), one sequential online round per scene on GT poses with the
`cpu` preset and its refinement (`refined_round`).

    python cue_parts.py SCENE ...
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from common import refined_round  # noqa: E402

PARTS = ("pixel", "feature", "colour", "combined")


def main():
    for scene in sys.argv[1:]:
        r = refined_round(Path(scene), record_cues=True)
        acc = {k: {c: [] for c in PARTS} for k in ("TP", "FP", "FN", "TN")}
        for name, cues in zip(r["names"], r["cues"]):
            m, g = r["refined"][name], r["gt"][name].astype(bool)
            for k, sel in (("TP", m & g), ("FP", m & ~g), ("FN", ~m & g), ("TN", ~m & ~g)):
                for c in PARTS:
                    if c in cues:
                        acc[k][c].append(cues[c][sel])
        print(Path(scene).name)
        for k, parts in acc.items():
            print(f"  {k}", {c: np.round(np.quantile(np.concatenate(v), [0.25, 0.5, 0.75]), 2).tolist()
                            for c, v in parts.items() if v}, flush=True)


if __name__ == "__main__":
    main()
