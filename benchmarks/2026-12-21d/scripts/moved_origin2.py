import json, sys
import numpy as np, torch
from storage.store import CampaignStore
reference, removed, *_ = torch.load("/work/exp/s16/reloc_args_r2.pt", weights_only=False)
survey_max = int(CampaignStore("/work/cache/camp/hold1").site("bench-site").at(0).reference_splat().ids.max())
m = json.load(open("/work/cache/camp/site/bench_indoor_ff_s11_r3/manifest.json"))
rm = reference.means.numpy(); ids = reference.ids.numpy()
for c in m["rounds"][1]["changes"]:
    if c["kind"] != "moved": continue
    b = c["box_before"]; lo = np.array(b["min"]) - 0.02; hi = np.array(b["max"]) + 0.02; lo[2] = 0.03
    inb = ((rm >= lo) & (rm <= hi)).all(1)
    r1 = [x["kind"] for x in m["rounds"][0]["changes"] if x.get("object_id") == c["object_id"]]
    print(c["object_name"], "round-1 change:", r1, "| Gaussians in box", inb.sum(), "from the survey", round(float((ids[inb] <= survey_max).mean()), 3))
