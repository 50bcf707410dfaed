"""The dev change-free rounds: the s11 and s15 sites regenerated with no changes (distractors only:
a moved light, exposure, white balance, gamma), against their dev references (GT poses, the `cpu`
preset + overrides): pixels flagged online, refined and by pairwise.
usage: changefree.py OUT.json 'section.key=value,…'"""
import json, os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
import common
from common import online_round
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import refine
from oscd_core.synthetic import cached_site, get_preset
from screen import parse

out, tag = Path(sys.argv[1]), sys.argv[2]
rows = json.loads(out.read_text()) if out.exists() else {}
for preset, seed in (("bench", 11), ("bench_outdoor_360", 15)):
    base = get_preset(preset)
    name = f"{base.name}_s{seed}"
    key = f"{tag}|{name}_nochange"
    if key in rows:
        continue
    site = cached_site(base.model_copy(update={"name": base.name + "_nochange",
                                               "changes": base.changes.model_copy(update={"n_changes": (0, 0)})}), seed)
    # the change-free site's reference capture is its dev scene's: use that scene's cached reference
    link = Path("/work/cache/bench_update") / site.name
    if not link.exists():
        link.symlink_to(Path("/work/cache/bench_update") / name)
    su = common.scene_setup(site)
    su["cfg"] = ChangeConfig.preset("cpu", parse(tag))
    det, on = online_round(su)
    pw = {v.name: (v.cue.reshape(v.height, v.width) > su["cfg"].baselines.pairwise_threshold).numpy()
          for v in det.state.views}
    ref = refine(det.state, progress=None)
    share = lambda ms: float(np.mean([m.mean() for m in ms.values()]))   # noqa: E731
    rows[key] = {"flagged_online": share(on), "flagged_refined": share(ref), "flagged_pairwise": share(pw)}
    print(key, " ".join(f"{k} {100 * v:.2f} %" for k, v in rows[key].items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
