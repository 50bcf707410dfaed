"""Refined masks that keep each frame's completed online mask instead of its mask before completion:
refined = complete(refined state ∪ completed online, the default's votes) ∪ completed online, against the
default. Fill 0.4, the code's segments; GT poses, the `cpu` preset (`fill_screen.scene_round`).
usage: fill_keep.py OUT.json SCENE[:CACHE_ROOT] …"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pathlib import Path  # noqa: E402

from fill_screen import completed, each_scene, scene_round  # noqa: E402

from oscd_core.change.segments import SegmentVotes, complete, pixel_segments  # noqa: E402
from oscd_core.eval.detect import scores  # noqa: E402

for key, spec, rows in each_scene(Path(sys.argv[1]), sys.argv[2:]):
    su, st, raw_on, raw_ref = scene_round(spec)
    fill = st.config.segment_fill
    on, default = completed(st, st.segments, raw_on, raw_ref, fill)
    labels = {v.name: pixel_segments(v, st.segments) for v in st.views}
    votes = SegmentVotes(int(st.segments.max()) + 1)
    for k in labels:
        votes.add(labels[k], raw_ref[k])
    whole = votes.whole(fill)
    keep = {k: complete(raw_ref[k] | on[k], labels[k], whole) for k in labels}
    gt = su["gt"]
    rows[key] = {"online": scores(on, gt)["f1"], "refined": scores(default, gt)["f1"],
                 "refined_keep_completed": scores(keep, gt)["f1"]}
    print(key, {k: round(v, 4) for k, v in rows[key].items()}, flush=True)
