"""Train the missing dev references (s15, s16) into /work/cache/bench_update."""
import sys, time
from pathlib import Path
import torch
torch.set_num_threads(1)
from oscd_core.change.config import ChangeConfig
from oscd_core.change.scene import SceneLayout
from oscd_core.recon.reference import build_reference
from oscd_core.synthetic import dev_suite
cfg = ChangeConfig.preset("cpu")
for scene in dev_suite():
    if scene.name not in sys.argv[1:]:
        continue
    t = time.time()
    layout = SceneLayout.from_dir(scene, use_gt_poses=True)
    ref, index = build_reference(layout.reference_images, Path("/work/cache/bench_update") / scene.name, layout.reference_model,
                                 train="cpu", pose=cfg.pose, progress=False)
    print(scene.name, len(ref.gaussians), round(time.time() - t), flush=True)
