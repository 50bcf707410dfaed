"""Run at 5545d66 (before the refitted C_feat became the default). screen.py with the feature relight's gain estimated edge-preservingly: the log-luminance ratio of
render and frame, median-filtered over a K×K window (then a Gaussian of `post` px), instead of the
ratio of the two luminances each blurred by a Gaussian of σ (`cues.relit`). A cast shadow or a lit
patch is a gain with a sharp boundary: the Gaussian smears the step into a band of wrong gain on both
sides, which XFeat then sees as change; the median keeps it.
usage: screen_relight.py OUT.json K POST 'section.key=value,…' SCENE…   (K 0: the Gaussian relight)"""
import math, os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-26/scripts"))
import cv2, numpy as np, torch
import oscd_core.change.cues as cues

K, POST = int(sys.argv[2]), float(sys.argv[3])
LOG_RANGE = math.log(3.0)        # the Gaussian relight's clip: gains in [1/3, 3]


def relit_median(image, target, sigma, eps=0.02, max_gain=3.0):
    d = torch.log(target.mean(1)[0] + eps) - torch.log(image.mean(1)[0] + eps)      # log gain, H×W
    q = ((d.clamp(-LOG_RANGE, LOG_RANGE) + LOG_RANGE) / (2 * LOG_RANGE) * 255).round().to(torch.uint8).numpy()
    med = cv2.medianBlur(q, K).astype(np.float32) / 255 * 2 * LOG_RANGE - LOG_RANGE
    g = torch.from_numpy(med)[None, None]
    if POST > 0:
        k = 2 * math.ceil(3 * POST) + 1
        g = cues._blur(g, k, POST)
    return (image * torch.exp(g)).clamp(0.0, 1.0)


if K > 0:
    cues.relit = relit_median
import screen  # noqa: E402
sys.argv = [sys.argv[0], sys.argv[1], sys.argv[4] + f",_relight=K{K}p{POST}"] + sys.argv[5:]
_parse = screen.parse
screen.parse = lambda text: {k: v for k, v in _parse(text).items() if not k.startswith("_")}
screen.main()
