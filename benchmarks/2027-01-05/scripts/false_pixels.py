"""Picture: the three frames of a scene with the most false pixels in the refined masks (GT poses, the
`cpu` preset, `refined_round`): frame | masks over it (green true, red false, blue missed) | the
frame's cue C (jet, 0 to 2).

    python false_pixels.py SCENE OUT.png
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from common import refined_round  # noqa: E402


def main():
    r = refined_round(Path(sys.argv[1]))
    st, gt, names = r["state"], r["gt"], r["names"]
    frames = {Path(f.name).stem: f for f in r["frames"]}
    worst = sorted(((r["refined"][n] & ~gt[n].astype(bool)).sum(), n) for n in names)[::-1][:3]
    rows = []
    for _, name in worst:
        v = st.views[names.index(name)]
        img = frames[Path(name).stem].image
        img = cv2.resize((img * 255).astype(np.uint8) if img.dtype != np.uint8 else img, (v.width, v.height))
        m, g = r["refined"][name], gt[name].astype(bool)
        over = img.copy()
        over[m & ~g], over[~m & g] = [255, 0, 0], [0, 0, 255]
        over[m & g] = (0.5 * over[m & g] + [0, 127, 0]).astype(np.uint8)
        cue = np.clip(v.cue.reshape(v.height, v.width).numpy() / 2, 0, 1)
        cue = cv2.applyColorMap((cue * 255).astype(np.uint8), cv2.COLORMAP_JET)[:, :, ::-1]
        rows.append(np.concatenate([img, over, cue], 1))
    cv2.imwrite(sys.argv[2], cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))
    print({n: int(k) for k, n in worst})


if __name__ == "__main__":
    main()
