"""Where the Gaussians earlier updates added are seen by round k (s11 campaign store): share of round k's
pixels rendered mostly by them, inside earlier changes' regions / round k's GT / elsewhere, and the
false positives there."""
import sys
from pathlib import Path
import numpy as np
from storage import CampaignStore
from oscd_core.eval.campaign import added_regions, stale_regions
from oscd_core.io import load_gt_masks
from oscd_core.synthetic import load_manifest

site_dir, store, site_id = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
site = CampaignStore(store).site(site_id)
man = load_manifest(site_dir)
survey = site.reference_splat(round=0)
print("survey", len(survey.ids))
for k in (2, 3):
    r = man["rounds"][k - 1]
    splat = site.reference_splat(round=k - 1)
    ids = splat.ids.numpy()
    new = ~np.isin(ids, survey.ids.numpy())
    op = splat.opacities.detach().numpy().reshape(-1) if hasattr(splat, "opacities") else None
    print(f"round {k}: splat {len(ids)}, added {new.sum()}")
    added = added_regions(site_dir, k, splat, survey.ids)
    stale = stale_regions(site_dir, k)
    gt = load_gt_masks(site_dir / r["gt_mask_dir"])
    names = [str(n) for n in site.view().frames(k)["names"]]
    masks = {Path(n).stem: site.masks(k, j, "refined") for j, n in enumerate(names)}
    tot = a_all = a_stale = a_gt = a_else = fp_else = fp_stale_a = 0
    for stem, g in gt.items():
        a = added[stem]; s = np.asarray(stale.get(stem, np.zeros_like(g)), bool); m = masks[stem]
        tot += g.size; a_all += a.sum(); a_gt += (a & g).sum(); a_stale += (a & s & ~g).sum()
        e = a & ~s & ~g
        a_else += e.sum(); fp_else += (m & e).sum(); fp_stale_a += (m & a & s & ~g).sum()
    f = lambda x: f"{100 * x / tot:.2f}%"
    print(f"  added area {f(a_all)}: on round-{k} GT {f(a_gt)}, on earlier changes only {f(a_stale)}, elsewhere {f(a_else)}")
    print(f"  false positives on added & earlier changes {f(fp_stale_a)}, on added elsewhere {f(fp_else)}")
