"""Refinement that cannot grow a Gaussian no view's pixel cue supports: per Gaussian, the largest
over views of its weight-averaged C_pix (or C_col, or max of both); Gaussians below t keep at most
their online value after refinement. GT poses, cpu preset. usage: gate_gauss.py OUT.json SCENE…"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np, torch
from common import refined_round
from oscd_core.eval.detect import scores

out = Path(sys.argv[1])
rows = json.loads(out.read_text()) if out.exists() else {}
TS = (0.3, 0.4, 0.5, 0.6, 0.7)


def online_values(st):
    """One value per Gaussian as the online round left it (the lobe's constant term)."""
    fork = st.fork()
    fork.drop_lobe()
    return fork.d.clone()


for scene in map(Path, sys.argv[2:]):
    if scene.name in rows:
        continue
    r = refined_round(scene, record_cues=True, before_refine=online_values)
    st, cues, d_on, on, ref = r["state"], r["cues"], r["before"], r["online"], r["refined"]
    N = st.d.shape[0]
    g = {k: torch.zeros(N) for k in ("pixel", "colour", "both")}
    for v, c in zip(st.views, cues):
        _, WT = v.matrices()
        den = torch.mv(WT, torch.ones(v.n_pixels))
        ok = den >= 1.0
        for k in ("pixel", "colour"):
            mean = torch.mv(WT, torch.from_numpy(np.ascontiguousarray(c[k].reshape(-1))).float()) / den.clamp_min(1e-9)
            g[k] = torch.where(ok, torch.maximum(g[k], mean), g[k])
    g["both"] = torch.maximum(g["pixel"], g["colour"])
    gt = r["gt"]
    row = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"]}
    d_ref = st.d.clone()
    grew = d_ref > d_on
    for k in g:
        for t in TS:
            held = (g[k] < t) & grew
            st.d = torch.where(held, d_on, d_ref)
            row[f"{k}<{t}"] = scores(st.refined_masks(), gt)["f1"]
            row[f"{k}<{t}_held"] = int(held.sum())
    st.d = d_ref
    row["grew"] = int(grew.sum())
    rows[scene.name] = row
    print(scene.name, " ".join(f"{a} {b:.4f}" if isinstance(b, float) else f"{a} {b}" for a, b in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
