"""Refined additions kept only on Gaussians some view's online mask flagged: per Gaussian g = max over
views of the share of its weight inside that view's online mask; an added pixel stays when the
Gaussians with g >= s carry >= half its weight. GT poses, cpu preset. usage: gate_on.py OUT.json SCENE…"""
import json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../2026-12-23c/scripts"))
from pathlib import Path
import numpy as np, torch
from common import refined_round
from oscd_core.eval.detect import scores

out = Path(sys.argv[1])
rows = json.loads(out.read_text()) if out.exists() else {}
SS = (0.1, 0.25, 0.5, 0.75)
for scene in map(Path, sys.argv[2:]):
    if scene.name in rows:
        continue
    r = refined_round(scene)
    st, gt, on, ref = r["state"], r["gt"], r["online"], r["refined"]
    N = st.d.shape[0]
    g = torch.zeros(N)
    for v in st.views:
        _, WT = v.matrices()
        den = torch.mv(WT, torch.ones(v.n_pixels))
        share = torch.mv(WT, torch.from_numpy(on[v.name].reshape(-1).astype(np.float32))) / den.clamp_min(1e-9)
        g = torch.where(den >= 1.0, torch.maximum(g, share), g)
    row = {"online": scores(on, gt)["f1"], "refined": scores(ref, gt)["f1"]}
    for s in SS:
        keep = (g >= s).float()
        masks = {}
        for v in st.views:
            W, _ = v.matrices()
            tot = torch.mv(W, torch.ones(N))
            a = (torch.mv(W, keep) / tot.clamp_min(1e-9)).numpy().reshape(v.height, v.width)
            add = ref[v.name] & ~on[v.name]
            masks[v.name] = on[v.name] | (add & (a >= 0.5))
        row[f"s{s}"] = scores(masks, gt)["f1"]
    rows[scene.name] = row
    print(scene.name, " ".join(f"{a} {b:.4f}" for a, b in row.items()), flush=True)
    out.write_text(json.dumps(rows, indent=1))
