"""Shapes of round 1's new Gaussians against the survey's kept ones in a campaign store (largest and smallest
scale, largest/middle ratio, opacity: 10/50/90/99th percentiles). usage: shape_diag.py STORE"""
import sys
import numpy as np, torch
from storage import CampaignStore
site = CampaignStore(sys.argv[1]).site("bench-site")
survey = site.reference_splat(round=0)
sp = site.reference_splat(round=1)
print([a for a in dir(sp) if not a.startswith("_")][:40])
ids = sp.ids.numpy(); new = ~np.isin(ids, survey.ids.numpy())
sc = sp.scales.detach()
sc = sc.exp() if (sc < 0).any() else sc
sc = sc.numpy()
op = sp.opacities.detach()
op = torch.sigmoid(op) if (op < 0).any() else op
op = op.numpy().reshape(-1)
for name, sel in (("survey-kept", ~new), ("added", new)):
    s = np.sort(sc[sel], 1)
    q = lambda x: " ".join(f"{np.percentile(x, p):.4f}" for p in (10, 50, 90, 99))
    print(name, sel.sum(), "max scale", q(s[:, 2]), "| min", q(s[:, 0]), "| ratio max/mid", q(s[:, 2] / s[:, 1]), "| opacity", q(op[sel]))
