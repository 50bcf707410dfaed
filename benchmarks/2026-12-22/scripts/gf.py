"""Snap masks to image edges by a guided filter (He et al. 2010) with the frame (+ render) as guide."""
import pickle, sys, numpy as np, torch
import torch.nn.functional as F
from oscd_core.eval.detect import scores
def box(x, r):   # x: C×H×W, mean over (2r+1)² window, edges replicated
    k = 2 * r + 1
    return F.avg_pool2d(F.pad(x[None], (r, r, r, r), mode="replicate"), k, stride=1)[0]
def guided(I, p, r, eps):
    # I: C×H×W guide, p: H×W input
    C, H, W = I.shape
    mI = box(I, r); mp = box(p[None], r)[0]
    cov_Ip = box(I * p[None], r) - mI * mp[None]
    II = (I[:, None] * I[None, :]).reshape(C * C, H, W)
    var = (box(II, r) - (mI[:, None] * mI[None, :]).reshape(C * C, H, W)).reshape(C, C, H, W)
    A = var.permute(2, 3, 0, 1) + eps * torch.eye(C)
    a = torch.linalg.solve(A, cov_Ip.permute(1, 2, 0)[..., None])[..., 0].permute(2, 0, 1)
    b = mp - (a * mI).sum(0)
    return (box(a, r) * I).sum(0) + box(b[None], r)[0]
import json
GRID = json.loads(sys.argv[1])
for name in sys.argv[2:]:
    src = "s18" if name.startswith("s") and len(name) == 2 else "s17"
    d = pickle.load(open(f"/work/exp/{src}/dump_{name}.pkl", "rb"))
    out = [name]
    for kind in ("online", "refined"):
        base = scores(d[kind], d["gt"])["f1"]
        row = [f"{kind} {base:.4f}"]
        for guide in ("both",):
            for r, eps in GRID:
                m2 = {}
                for n, m in d[kind].items():
                    I = torch.from_numpy(np.asarray(d["image"][n], np.float32)).permute(2, 0, 1)
                    if guide == "both":
                        I = torch.cat([I, torch.from_numpy(np.asarray(d["render"][n], np.float32)).permute(2, 0, 1)])
                    q = guided(I, torch.from_numpy(m.astype(np.float32)), r, eps)
                    m2[n] = (q > 0.5).numpy()
                row.append(f"{guide} r{r} e{eps:g} {scores(m2, d['gt'])['f1'] - base:+.4f}")
        out.append(" | ".join(row))
    print("\n  ".join(out), flush=True)
