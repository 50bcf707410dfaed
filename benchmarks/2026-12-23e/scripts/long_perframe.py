"""Per-frame online and pairwise (C > 1) true / false positives and misses along a round (GT poses, the
`cpu` preset as it was before the direction lobe, sequential). Usage: long_perframe.py SITE OUT.json,
e.g. the 1000-frame s15 site /work/cache/bench_update/long/bench_outdoor_360_s15_n1000."""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import scene_setup            # noqa: E402
from pathlib import Path

import numpy as np

from oscd_core.change.online import OnlineDetector, detect_online
from oscd_core.config import apply_overrides

site, out = Path(sys.argv[1]), Path(sys.argv[2])
su = scene_setup(site)
cfg = apply_overrides(su["cfg"], {"keep_cues": True, "fusion.value_sh_degree": 0})
det = OnlineDetector(su["ref"], su["index"], cfg)


def counts(m, g):
    return [int((m & g).sum()), int((m & ~g).sum()), int((~m & g).sum())]


rows = []
for r in detect_online(su["ref"], su["index"], su["frames"], cfg, detector=det, poses=su["poses"], progress=False,
                       sequential=True):
    g = su["gt"][r.name].astype(bool)
    pairwise = np.asarray(r.cues["combined"]).reshape(g.shape) > cfg.baselines.pairwise_threshold
    rows.append({"name": r.name, "online": counts(r.mask, g), "pairwise": counts(pairwise, g), "gt": int(g.sum())})
    r.cues = None      # the round's results are kept: drop each frame's cue maps once scored
out.write_text(json.dumps(rows))
