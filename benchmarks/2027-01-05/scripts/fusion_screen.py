"""Screen of fusion settings: one online round per scene (GT poses, the `cpu` preset with the given
overrides), then the preset's refinement; F1 and flagged share of the online and refined masks (both
completed to whole segments, as the preset does).

    python fusion_screen.py OUT.json [SECTION.KEY=VALUE ...] SCENE[:CACHE_ROOT] ...

SECTION.KEY=VALUE as `oscd ... --set` takes them (`oscd_core.config.parse_assignments`).
"""
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2027-01-03/scripts"))
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from fill_screen import each_round  # noqa: E402

from oscd_core.change.online import refine  # noqa: E402
from oscd_core.config import parse_assignments  # noqa: E402
from oscd_core.eval.detect import scores  # noqa: E402


def flagged(masks):
    return float(np.mean([m.mean() for m in masks.values()]))


def main():
    out = Path(sys.argv[1])
    sets = [a for a in sys.argv[2:] if "=" in a and a.split("=", 1)[0].count(".") == 1]
    overrides = parse_assignments(sets)
    t0 = time.time()
    for key, rows, su, det, on in each_round(out, sys.argv[2 + len(sets):], overrides):
        ref = refine(det.state, progress=None)
        rows[key] = {"online": scores(on, su["gt"])["f1"], "refined": scores(ref, su["gt"])["f1"],
                     "flagged_online": flagged(on), "flagged_refined": flagged(ref), "overrides": overrides}
        print(key, f"{time.time() - t0:.0f}s in all", {k: round(v, 4) for k, v in rows[key].items() if k != "overrides"},
              flush=True)


if __name__ == "__main__":
    main()
