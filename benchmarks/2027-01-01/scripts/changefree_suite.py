"""A suite's change-free rounds: each scene regenerated with no changes (distractors only: a moved light,
exposure, white balance, gamma) and compared against that scene's cached reference (the same survey),
GT poses, the `cpu` preset: pixels flagged online, refined and by pairwise (issue 13 item 2's bounds:
1 % online, 2 % refined).
usage: changefree_suite.py SUITE CACHE OUT.json [SECTION.KEY=VALUE ...]   (CACHE: where `oscd bench detect`
cached the references; KEY=VALUE: settings over the `cpu` preset, as `oscd ... --set` takes them)"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path

import numpy as np

from common import online_round, scene_setup
from oscd_core.change.online import refine
from oscd_core.config import parse_assignments
from oscd_core.synthetic import SUITES, cached_site, get_preset

suite, cache, out = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
overrides = parse_assignments(sys.argv[4:])
rows = json.loads(out.read_text()) if out.exists() else {}
for preset, seed in SUITES[suite]:
    base = get_preset(preset)
    scene = f"{base.name}_s{seed}"
    if scene in rows:
        continue
    site = cached_site(base.model_copy(update={"name": base.name + "_nochange",
                                               "changes": base.changes.model_copy(update={"n_changes": (0, 0)})}), seed)
    link = cache / site.name        # the change-free site's survey is its scene's: share the cached reference
    if not link.exists():
        link.symlink_to(cache / scene)
    su = scene_setup(site, cache, overrides)
    cfg = su["cfg"]
    det, on = online_round(su)
    pw = {v.name: (v.cue.reshape(v.height, v.width) > cfg.baselines.pairwise_threshold).numpy() for v in det.state.views}
    refined = refine(det.state, progress=None)
    share = lambda ms: float(np.mean([np.asarray(m).mean() for m in ms.values()]))   # noqa: E731
    rows[scene] = {"flagged_online": share(on), "flagged_refined": share(refined), "flagged_pairwise": share(pw)}
    print(scene, " ".join(f"{k} {100 * v:.2f} %" for k, v in rows[scene].items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
