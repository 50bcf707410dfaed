import pickle,numpy as np,torch,time,sys
torch.set_num_threads(1)
from oscd_core.change.snap import edge_guide, snap_mask
from oscd_core.eval.detect import scores
for name, src, r in (("s15","s17",6),("s11","s17",6),("s13","s17",6),("s0","s18",10),("s1","s18",10),("s2","s18",10)):
    d=pickle.load(open(f'/work/exp/{src}/dump_{name}.pkl','rb'))
    row=[name]
    for kind in ("online","refined"):
        base=scores(d[kind],d['gt'])['f1']; row.append(f"{kind} {base:.4f}")
        for s in (1,2,3):
            ts=[]; out={}
            for n,m in d[kind].items():
                g=edge_guide(d['image'][n], d['render'][n]); t=time.perf_counter(); out[n]=snap_mask(m,g,r,1e-4,s); ts.append(time.perf_counter()-t)
            row.append(f"s{s} {scores(out,d['gt'])['f1']-base:+.4f} {np.median(ts)*1e3:.0f}ms")
    print(" | ".join(row), flush=True)
