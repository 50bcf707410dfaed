"""compute_cues with and without the relit feature cue, alternately, on dev s15 frames (one thread): median ms."""
import pickle, time, json, numpy as np, torch
from oscd_core.change.cues import compute_cues, get_dense_features
from oscd_core.change.config import ChangeConfig
torch.set_num_threads(1)
d = pickle.load(open('/work/exp/s17/dump_s15.pkl', 'rb'))
names = sorted(d['image'])
on = ChangeConfig.preset("cpu").cues
off = on.model_copy(update={"feature_relight_sigma": 0.0})
feat = get_dense_features(on)
t = {"on": [], "off": []}
for rep in range(3):
    for n in names:
        for k, cfg in (("on", on), ("off", off)) if rep % 2 == 0 else (("off", off), ("on", on)):
            t0 = time.perf_counter(); compute_cues(d['image'][n], d['render'][n], cfg, feat); t[k].append((time.perf_counter() - t0) * 1e3)
res = {k: float(np.median(v)) for k, v in t.items()}
res["ratio"] = res["on"] / res["off"]
print(json.dumps(res))
