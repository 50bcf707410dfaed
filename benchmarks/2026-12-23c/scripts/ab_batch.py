"""XFeat dense passes of the feature cue: two calls (render, relit frame) vs one batch of 2, 640x480, one thread."""
import time, numpy as np, torch
torch.set_num_threads(1)
from PIL import Image
from pathlib import Path
from oscd_core.change.config import ChangeConfig
from oscd_core.change.cues import get_dense_features
from oscd_core.features import xfeat_forward
cfg = ChangeConfig.preset("cpu").cues
ext = get_dense_features(cfg)
imgs = sorted(Path("/root/.cache/oscd/synthetic/bench_indoor_ff_s11/inference_scene/images").glob("*"))[:4]
import cv2
ims = [np.asarray(Image.open(p).convert("RGB").resize((320, 240)), dtype=np.float32) / 255 for p in imgs]
xe = ext.extractor
def prep(im):
    im2 = cv2.resize(im, (640, 480), interpolation=cv2.INTER_LINEAR)
    return xe._prepare(im2)[0]
T = {"two": [], "batch2": []}
for rep in range(6):
    for a, b in zip(ims, ims[1:]):
        xa, xb = prep(a), prep(b)
        with torch.inference_mode():
            order = ("two", "batch2") if rep % 2 == 0 else ("batch2", "two")
            for k in order:
                t0 = time.perf_counter()
                if k == "two":
                    ra = xfeat_forward(xe.model.net, xa, heads=False); rb = xfeat_forward(xe.model.net, xb, heads=False)
                else:
                    r = xfeat_forward(xe.model.net, torch.cat([xa, xb]), heads=False)
                T[k].append(time.perf_counter() - t0)
            same = torch.equal(ra, r[:1]) and torch.equal(rb, r[1:])
            diff = max(float((ra - r[:1]).abs().max()), float((rb - r[1:]).abs().max()))
print({k: round(float(np.median(v)) * 1e3, 1) for k, v in T.items()}, "equal", same, "maxdiff", diff, xa.shape)
