import json, logging, sys, time
import numpy as np, torch
logging.basicConfig(level=logging.WARNING); logging.getLogger("oscd_core.update.relocate").setLevel(logging.DEBUG)
from oscd_core.gaussians import typical_spacing as _spacing
from oscd_core.update.relocate import relocate_moved, floor_plane
torch.set_num_threads(1)
reference, removed, new, images, cams, targets, extent, cfg, nid = torch.load(sys.argv[1], weights_only=False)
from oscd_core.update import UpdateConfig
cfg = UpdateConfig(**{**{k: v for k, v in cfg.model_dump().items() if not k.startswith("relocate")}, "relocate_moved": True, **(json.loads(sys.argv[2]) if len(sys.argv) > 2 else {})})
rm = reference.means.numpy()
print("floor", floor_plane(cams, rm, cfg.relocate_link * _spacing(rm)))
t = time.time()
out, removed2, tried, ids, nid2 = relocate_moved(reference, removed, new, images, cams, targets, cfg, nid)
print("s", round(time.time() - t, 1))
for r in tried:
    rec = r.record(); c = np.array(reference.means[0:0].numpy())
    print(rec)
print("removed before", int(removed.sum()), "after", int(removed2.sum()), "moved ids", len(ids))
