import sys
from pathlib import Path
import numpy as np, torch

from oscd_core.change.config import ChangeConfig
from oscd_core.change.cues import compute_cues, get_dense_features
from oscd_core.config import parse_assignments
from oscd_core.eval.campaign import changes_hull
from oscd_core.io import load_gt_masks, read_colmap_model, read_image
from oscd_core.render import rasterize
from oscd_core.synthetic import load_manifest
from storage import CampaignStore
store, site_dir, k, frame, obj = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
ov = parse_assignments(sys.argv[6:])
m = load_manifest(site_dir)
rk = site_dir / m["rounds"][k - 1]["dir"]
site = CampaignStore(store).site("bench-site")
for tag, r in (("stored", k - 1), ("survey", 0)):
    g = site.reference_splat(round=r)
    cam = read_colmap_model(rk / "inference_scene" / "sparse_gt").cameras[frame + ".png"]
    img = np.asarray(read_image(rk / "inference_scene" / "images" / (frame + ".png")), np.float32)
    img = img / 255 if img.max() > 1.5 else img
    with torch.no_grad():
        ren = rasterize(g, cam).color.clamp(0, 1).numpy()
    gt = load_gt_masks(rk / "gt_mask")[frame]
    ch = [c for c in m["changes"] if c["round"] == k and c["object_name"] == obj]
    sel = changes_hull(cam, ch) & gt
    rest = ~gt
    cfg = ChangeConfig.preset("cpu", ov).cues
    c = compute_cues(img, ren, cfg, get_dense_features(cfg))
    q = lambda x, s: np.percentile(x[s], [25, 50, 75]).round(3).tolist()
    print(tag, obj, "px", sel.sum(), {n: q(getattr(c, n).numpy(), sel) for n in ("pixel", "feature", "colour", "combined")})
    print("   unchanged", {n: q(getattr(c, n).numpy(), rest) for n in ("pixel", "feature", "colour", "combined")})
    print("   frame/render ratio at obj (median per channel)", np.median(img[sel] / np.maximum(ren[sel], 1e-3), 0).round(3), "elsewhere", np.median(img[rest] / np.maximum(ren[rest], 1e-3), 0).round(3))
    print("   |frame-render| at obj", np.abs(img[sel] - ren[sel]).mean().round(4), "elsewhere", np.abs(img[rest] - ren[rest]).mean().round(4))
