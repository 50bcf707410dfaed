"""Refined-addition false pixels per frame of one GT-pose round (online, then refinement), and sheets of the
four frames with the most (frame, GT, combined cue, masks: red added false, green added right, magenta online
false). usage: adds_sheet.py SCENE OUT_DIR"""
import os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np, cv2, torch
from common import online_round, scene_setup
from oscd_core.change.online import refine
scene = Path(sys.argv[1]); out = Path(sys.argv[2]); out.mkdir(parents=True, exist_ok=True)
su = scene_setup(scene)
det, on = online_round(su)
st = det.state
ref = refine(st, progress=None)
gt = su["gt"]
rows = []
for i, v in enumerate(st.views):
    g = gt[v.name]; o = on[v.name]; r = ref[v.name]
    if g.shape != o.shape: g = cv2.resize(g.astype(np.uint8), o.shape[::-1], interpolation=cv2.INTER_NEAREST).astype(bool)
    add = r & ~o
    rows.append((i, v.name, int((add & ~g).sum()), int((add & g).sum()), int((o & ~g).sum()), int((~r & g).sum())))
rows.sort(key=lambda t: -t[2])
tot = sum(g.size for g in gt.values())
print("total add FP %.4f%%  add TP %.4f%%" % (100*sum(r[2] for r in rows)/tot, 100*sum(r[3] for r in rows)/tot))
for r in rows[:8]: print(r)
frames = {f.name: f for f in su["frames"]}
for i, name, *_ in rows[:4]:
    v = st.views[i]; H, W = v.height, v.width
    img = det.images[name] if name in det.images else None
    fr = cv2.imread(str(next(Path(scene/"inference_scene"/"images").glob(name+".*"))))
    fr = cv2.resize(fr, (W, H))
    cue = (np.clip(v.cue.reshape(H, W).numpy()/2, 0, 1)*255).astype(np.uint8)
    g = gt[name]; g = cv2.resize(g.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
    o = on[name]; r = ref[name]
    vis = fr.copy(); vis[r & ~o & ~g] = (0, 0, 255); vis[r & ~o & g] = (0, 255, 0); vis[o & ~g] = (255, 0, 255)
    gtv = fr.copy(); gtv[g] = (gtv[g]*0.4 + np.array([0, 255, 255])*0.6).astype(np.uint8)
    sheet = np.concatenate([fr, gtv, cv2.cvtColor(cue, cv2.COLOR_GRAY2BGR), vis], 1)
    cv2.imwrite(str(out/f"{name}.png"), sheet)
