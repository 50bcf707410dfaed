"""One online round per scene (GT poses, the cpu preset + overrides), then its refinement twice from
the same final state: as configured, and with `fusion.decay_views` 0 (the decay online only).
usage: decay_online_only.py OUT.json 'section.key=value,…' SCENE…"""
import os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-26/scripts"))
from pathlib import Path
from screen import each_round, save
from oscd_core.change.online import refine
from oscd_core.eval.detect import scores

out, tag = Path(sys.argv[1]), sys.argv[2]
for rows, key, su, det, on in each_round(out, tag, sys.argv[3:]):
    st = det.state
    plain = st.fork()
    plain.config = plain.config.model_copy(update={"decay_views": 0})
    gt = su["gt"]
    row = {"online": scores(on, gt)["f1"]}
    row["refined_plain"] = scores(refine(plain, progress=None), gt)["f1"]
    row["refined"] = scores(refine(st, progress=None), gt)["f1"]
    rows[key] = row
    save(out, rows, key)
