"""F1 of the GT masks themselves shifted by their boundary: each frame's GT dilated or eroded by k px
(3×3 cross steps) scored against the GT (the project's scores()): what a mask whose boundary is off by
k px everywhere, and otherwise perfect, gets. usage: boundary_ceiling.py OUT.json SCENE…"""
import json, sys
from pathlib import Path
import cv2
import numpy as np
from oscd_core.change.scene import SceneLayout
from oscd_core.eval.detect import scores
from oscd_core.io import load_gt_masks

rows = {}
kernel = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
for scene in map(Path, sys.argv[2:]):
    gt = load_gt_masks(SceneLayout.from_dir(scene, use_gt_poses=True).gt_masks)
    row = {}
    for k in (1, 2, 3):
        for name, op in (("dilated", cv2.dilate), ("eroded", cv2.erode)):
            m = {n: op(g.astype(np.uint8), kernel, iterations=k).astype(bool) for n, g in gt.items()}
            row[f"{name}_{k}px"] = scores(m, gt)["f1"]
    rows[scene.name] = row
    print(scene.name, " ".join(f"{k} {v:.3f}" for k, v in row.items()), flush=True)
Path(sys.argv[1]).write_text(json.dumps(rows, indent=1))
