"""usage: cue_parts.py SCENE…: per frame and GT component (px, mean C_pix, mean C_feat, online recall), and
the frame's mean C_pix / C_feat off the GT; GT poses, the cpu preset with cues.colour_floor = $COLOUR_FLOOR
(default 0: without the colour cue, as measured in session 26)."""
import sys
import os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from common import online_round, scene_setup
from pathlib import Path
import numpy as np, cv2
from oscd_core.change.config import ChangeConfig
import oscd_core.change.online as O
rec = []
orig = O.compute_cues
def wrap(*a, **k):
    c = orig(*a, **k); rec.append(c); return c
O.compute_cues = wrap
for scene in map(Path, sys.argv[1:]):
    rec.clear()
    su = scene_setup(scene)
    su["cfg"] = ChangeConfig.preset("cpu", {"cues.colour_floor": float(os.environ.get("COLOUR_FLOOR", "0"))})
    det, on = online_round(su)
    cs = [c for c in rec if c.pixel.shape[0] > 10][-len(on):]
    for (k, m), c in zip(sorted(on.items()), cs):
        g = su["gt"][k]; n, lab = cv2.connectedComponents(g.astype(np.uint8))
        px, ft = c.pixel.numpy(), c.feature.numpy()
        print(scene.name, k, [(int((lab==i).sum()), round(float(px[lab==i].mean()),2), round(float(ft[lab==i].mean()),2), round(float(on[k][lab==i].mean()),2)) for i in range(1,n) if (lab==i).sum()>50],
              "bg", round(float(px[~g].mean()),3), round(float(ft[~g].mean()),3))
