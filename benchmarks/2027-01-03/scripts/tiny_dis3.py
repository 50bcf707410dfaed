"""The tests' tiny distractor-only round (as tests/test_change.py's fixtures build it): online, refined,
pairwise flagged shares, with segment completion on and off (same fusion)."""
import os
import sys, tempfile
import numpy as np
from oscd_core.change import ChangeConfig, OnlineDetector, SceneLayout, detect_online, frames_from_folder, inference_camera
from oscd_core.change.baselines import pairwise_masks
from oscd_core.pose import PoseConfig
from oscd_core.recon.reference import build_reference
from oscd_core.recon.train import TrainConfig
from oscd_core.synthetic import cached_site, get_preset
import torch
torch.set_num_threads(1)
site = cached_site("tiny", 1)
base = get_preset("tiny")
dcfg = base.model_copy(update={"name": "tiny_indoor_ff_distractors_only",
                               "changes": base.changes.model_copy(update={"n_changes": (0, 0)})})
dis = cached_site(dcfg, 1)
tc = TrainConfig.preset("test", iterations=500, max_side=160, holdout_every=0, init_scale=0.5)
lay = SceneLayout.from_dir(site)
ref, index = build_reference(lay.reference_images, tempfile.mkdtemp(), lay.reference_model, train=tc,
                             pose=PoseConfig.preset("cpu"), progress=False)
from oscd_core.change.segments import SegmentVotes, complete, pixel_segments, reference_segments
cfg = ChangeConfig.preset("cpu", {"fusion.segment_fill": None})
lay = SceneLayout.from_dir(dis)
det = OnlineDetector(ref, index, cfg, keep_views=True)
frames = frames_from_folder(lay.inference_images, inference_camera(lay, ref.cameras))
res = [r for r in detect_online(ref, index, frames, cfg, detector=det, progress=False) if r.ok]
pw = float(np.mean([m.mean() for m in pairwise_masks(det.cues).values()]))
st = det.state
raw_on = {r.name: r.mask for r in res}
raw_ref = det.refine()
seg = reference_segments(ref.gaussians, list(ref.cameras.values()), 1.5, 3.0)
n = int(seg.max()) + 1
print("segments", n, "sizes", np.bincount(seg[seg >= 0]).tolist(), "pairwise", round(100 * pw, 2))
names = [v.name for v in st.views]
labels = [pixel_segments(v, seg) for v in st.views]
for nm, lab in zip(names, labels):
    for k in range(n):
        tot = int((lab == k).sum())
        if tot:
            print(f"view {nm} seg {k}: px {tot} flagged {float(raw_ref[nm].reshape(-1)[lab == k].mean()):.2f}")
for t in (0.45, 0.5, 0.55, 0.6, 0.7):
    votes = SegmentVotes(n)
    for i, nm in enumerate(names):
        votes.add(labels[i], raw_ref[nm])
    w = votes.whole(t)
    rf = {nm: complete(raw_ref[nm], labels[i], w) for i, nm in enumerate(names)}
    votes, on = SegmentVotes(n), {}
    for i, nm in enumerate(names):
        votes.add(labels[i], raw_on[nm]); on[nm] = complete(raw_on[nm], labels[i], votes.whole(t))
    share = lambda ms: 100 * float(np.mean([m.mean() for m in ms.values()]))
    print(f"t{t}: online {share(on):.2f} % refined {share(rf):.2f} %", flush=True)
