"""The update bench's split of one dev scene for the side scripts: the cached reference, the
inference views (every 5th held out), GT masks and the survey's views at the working size."""
from pathlib import Path

import oscd_core.eval.update as EU
from oscd_core.change.scene import SceneLayout
from oscd_core.gaussians import Gaussians
from oscd_core.io import load_gt_masks, read_colmap_model
from oscd_core.recon.train import TrainConfig
from oscd_core.synthetic import dev_suite


def load(name: str, cache: Path = Path("/work/cache/bench_update")):
    scene = [p for p in dev_suite() if p.name == name][0]
    ref = Gaussians.load_ply(cache / name / "reference.ply")
    layout = SceneLayout.from_dir(scene)
    tcfg = TrainConfig.preset("cpu")
    inf_model, ref_model = read_colmap_model(layout.inference_model), read_colmap_model(layout.reference_model)
    inf = EU._load_views(layout.inference_images, inf_model.cameras, tcfg.max_side)
    ref_views = EU._load_views(layout.reference_images, ref_model.cameras, tcfg.max_side)
    return scene, ref, tcfg, inf, load_gt_masks(layout.gt_masks), ref_views
