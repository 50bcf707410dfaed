"""Cost of the online mask with and without the completion to whole segments: one online round of a scene
(GT poses), then each view's `online_mask` timed with `fusion.segment_fill` on and off, interleaved,
`REPS` passes; medians per frame (ms). Also the refined masks' pass (`refined_masks`) both ways."""
import json, os, sys, time
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np
from common import online_round, scene_setup

REPS = 3
out, rows = Path(sys.argv[1]), {}
for scene in map(Path, sys.argv[2:]):
    su = scene_setup(scene)
    det, _ = online_round(su)
    st = det.state
    fill = st.config.segment_fill
    t = {"on": [], "off": [], "refined_on": [], "refined_off": []}
    for _ in range(REPS):
        for i in range(len(st.views)):
            for key, value in (("on", fill), ("off", None)):
                st.config = st.config.model_copy(update={"segment_fill": value})
                st.votes = None if i == 0 else st.votes
                t0 = time.perf_counter(); st.online_mask(i); t[key].append(1e3 * (time.perf_counter() - t0))
        for key, value in (("refined_on", fill), ("refined_off", None)):
            st.config = st.config.model_copy(update={"segment_fill": value})
            t0 = time.perf_counter(); st.refined_masks(); t[key].append(1e3 * (time.perf_counter() - t0) / len(st.views))
    st.config = st.config.model_copy(update={"segment_fill": fill})
    rows[scene.name] = {k: float(np.median(v)) for k, v in t.items()}
    rows[scene.name]["segments"] = int(st.segments.max()) + 1
    print(scene.name, {k: round(v, 2) for k, v in rows[scene.name].items()}, flush=True)
out.write_text(json.dumps(rows, indent=1))
