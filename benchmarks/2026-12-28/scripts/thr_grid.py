"""Online masks at threshold T_on, refined masks at several thresholds from one refinement (before
`fusion.online_mask_threshold` existed, T_on was `mask_threshold` alone).
GT poses, cpu preset. usage: thr_grid.py OUT.json T_on SCENE…"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from common import online_round, scene_setup
from oscd_core.change.config import ChangeConfig
from oscd_core.change.online import refine
from oscd_core.eval.detect import scores

out, t_on = Path(sys.argv[1]), float(sys.argv[2])
rows = json.loads(out.read_text()) if out.exists() else {}
for scene in map(Path, sys.argv[3:]):
    key = f"{t_on}|{scene.name}"
    if key in rows:
        continue
    su = scene_setup(scene)
    su["cfg"] = ChangeConfig.preset("cpu", {"fusion.mask_threshold": t_on, "fusion.online_mask_threshold": t_on})
    det, on = online_round(su)
    st = det.state
    refine(st, progress=None)
    gt = su["gt"]
    row = {"online": scores(on, gt)["f1"], "flagged_online": float(np.mean([m.mean() for m in on.values()]))}
    for t in (0.45, 0.475, 0.5, 0.525, 0.55):
        st.config = st.config.model_copy(update={"mask_threshold": t})
        ref = st.refined_masks()
        row[f"ref{t}"] = scores(ref, gt)["f1"]
        row[f"flag{t}"] = float(np.mean([m.mean() for m in ref.values()]))
    rows[key] = row
    print(key, " ".join(f"{a} {b:.4f}" for a, b in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
