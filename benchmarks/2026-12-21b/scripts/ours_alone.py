"""(d) default alone on one dev scene from the cached reference PLY (no (b), no (c) before it);
`no-anchor`: also without the colour fit's anchors; `caps`: also with 900 + 450 step caps."""
import json, sys
from pathlib import Path
import torch
import oscd_core.eval.update as EU
from oscd_core.gaussians import Gaussians
from oscd_core.synthetic import dev_suite
from oscd_core.update import UpdateConfig
torch.set_num_threads(1)
name = sys.argv[1]
sc = [p for p in dev_suite() if p.name == name][0]
ref = Gaussians.load_ply(Path("/work/cache/bench_update") / name / "reference.ply")
EU._scratch = lambda frames, model, tcfg, cache_dir, progress: (ref, 0.0)
methods = {"ours": UpdateConfig.preset("cpu")}
if len(sys.argv) > 2 and sys.argv[2] == "paper-first":
    methods = {"paper": "paper", **methods}
if len(sys.argv) > 2 and sys.argv[2] == "caps":
    methods = {"ours": UpdateConfig.preset("cpu"),
               "variant": UpdateConfig.preset("cpu", selective_iterations=900, global_iterations=450)}
if len(sys.argv) > 2 and sys.argv[2] == "no-anchor":
    methods = {"ours": UpdateConfig.preset("cpu", color_fit_anchor_weight=0.0), "variant": UpdateConfig.preset("cpu")}
r = EU.benchmark_update_scene(sc, ref, "cpu", methods, with_lpips=False, cache_dir=None)
for m in methods:
    print(name, sys.argv[2:], m, repr(r[m]["psnr"]), r[m]["psnr_changed"], r[m]["psnr_unchanged"], r[m]["seconds"], r["fading_db"][m], flush=True)
Path(f"/work/exp/s14/ours_alone_{name}_{'_'.join(sys.argv[2:]) or 'default'}.json").write_text(json.dumps({m: r[m] for m in methods} | {"fading_db": r["fading_db"], "fading_db_all_unseen": r["fading_db_all_unseen"], "update": r["update"]}, indent=1, default=float))
