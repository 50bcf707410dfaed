"""Long rounds: refined masks with the lobe and with one value, against the online masks: false and missed
pixels, and the false ones more than 10 px from a change (GT poses, the cpu preset at dc13b20: 10 steps per
view). usage: refine_lobe_errors.py SCENE…"""
import os
import sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup
from pathlib import Path
import numpy as np
from scipy import ndimage
import oscd_core.change.fusion as F
from oscd_core.eval.detect import scores
for scene in map(Path, sys.argv[1:]):
    su = scene_setup(scene); det, on = online_round(su); st = det.state; gt = su["gt"]
    n = st.config.refinement_steps(len(st.views))
    res = {"online": on}
    for name in ("lobe", "one"):
        f = st.fork()
        if name == "one": f.drop_lobe()
        F.optimise(f, n, progress=None); res[name] = f.refined_masks()
    dist = {k: ndimage.distance_transform_edt(~gt[k]) for k in on}
    for name, m in res.items():
        fp = sum(int((m[k] & ~gt[k]).sum()) for k in on); fn = sum(int((gt[k] & ~m[k]).sum()) for k in on)
        far = sum(int((m[k] & ~gt[k] & (dist[k] > 10)).sum()) for k in on)
        print(scene.name, name, f"F1 {scores(m, gt)['f1']:.4f} false {fp} (>10 px from a change {far}) missed {fn}", flush=True)
