"""The refinement's additions drawn on a scene's frames (GT poses, the cpu preset): per frame, the frame,
the reference's render, C/2 and the masks: online true (green) / false (red), added by refinement true
(cyan) / false (magenta), missed (orange). usage: refine_adds_image.py SCENE FRAME,FRAME… OUT.png"""
import os
import sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import cv2
import numpy as np
import torch
from common import refined_round
from oscd_core.render import rasterize

scene = Path(sys.argv[1])
r = refined_round(scene)
on, ref, gt, st = r["online"], r["refined"], r["gt"], r["state"]
rows = []
for i in (int(x) for x in sys.argv[2].split(",")):
    v = st.views[i]
    k = v.name
    img = cv2.resize(cv2.imread(str(next((scene / "inference_scene" / "images").glob(k + ".*")))), (v.width, v.height))
    with torch.no_grad():
        out = rasterize(r["ref"].gaussians if hasattr(r["ref"], "gaussians") else r["ref"], v.camera)
    render = (out.color.clamp(0, 1).numpy()[..., ::-1] * 255).astype(np.uint8)
    cue = cv2.cvtColor((np.clip(v.cue.reshape(v.height, v.width).numpy() / 2, 0, 1) * 255).astype(np.uint8),
                       cv2.COLOR_GRAY2BGR)
    add = ref[k] & ~on[k]
    e = img.copy()
    e[on[k] & gt[k]] = (0, 255, 0)
    e[on[k] & ~gt[k]] = (0, 0, 255)
    e[add & ~gt[k]] = (255, 0, 255)
    e[add & gt[k]] = (255, 255, 0)
    e[gt[k] & ~ref[k]] = (0, 128, 255)
    rows.append(np.hstack([img, render, cue, e]))
cv2.imwrite(sys.argv[3], np.vstack(rows))
