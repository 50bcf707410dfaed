"""Profile the update's global step on one dev scene (cached reference)."""
import cProfile, pstats, sys, time
from pathlib import Path
import torch
import oscd_core.eval.update as EU
import oscd_core.update.scene_update as SU
from oscd_core.gaussians import Gaussians
from oscd_core.synthetic import dev_suite
from oscd_core.update import UpdateConfig
torch.set_num_threads(1)
name = sys.argv[1]; n_glob = int(sys.argv[2])
sc = [p for p in dev_suite() if p.name == name][0]
ref = Gaussians.load_ply(Path("/work/cache/bench_update") / name / "reference.ply")
EU._scratch = lambda frames, model, tcfg, cache_dir, progress: (ref, 0.0)
orig = SU.optimise_merged
def prof(*a, **k):
    pr = cProfile.Profile(); t = time.perf_counter(); pr.enable()
    r = orig(*a, **k)
    pr.disable(); print("global seconds", time.perf_counter() - t, "n", len(a[0]))
    pstats.Stats(pr).sort_stats("cumulative").print_stats(45)
    pstats.Stats(pr).sort_stats("tottime").print_stats(25)
    return r
SU.optimise_merged = prof
cfg = UpdateConfig.preset("cpu", global_iterations=n_glob, selective_iterations=100)
r = EU.benchmark_update_scene(sc, ref, "cpu", {"ours": cfg}, with_lpips=False, cache_dir=None)
print(r["update"]["ours"]["seconds"])
