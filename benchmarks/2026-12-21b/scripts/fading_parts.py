"""Where (d)'s fading dB come from on one dev scene: fading_parts.py SCENE_NAME OUT.json ['{overrides}']."""
import json, sys, time
from pathlib import Path
import numpy as np, torch
import bench_split
import oscd_core.eval.update as EU
from oscd_core.metrics import psnr
from oscd_core.eval.campaign import changes_hull
from oscd_core.gaussians import Gaussians
from oscd_core.update import UpdateConfig, update_scene
from oscd_core.update.unseen import unseen_pixels

name, out = sys.argv[1], Path(sys.argv[2])
over = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
torch.set_num_threads(1)
scene, ref, tcfg, inf, gt, ref_views = bench_split.load(name)
train = [i for i in range(len(inf)) if i % 5 != 0]
frames = [(inf[i][1], inf[i][2]) for i in train]
masks = [gt.get(inf[i][0]) for i in train]
ref_cams = [c for _, _, c in ref_views]
import oscd_core.update.scene_update as SU
def _kb(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) / 1e6
MEM = []
def _wrap(fn, label):
    def run(*a, **k):
        Path("/proc/self/clear_refs").write_text("5")
        before = _kb("VmRSS:")
        res = fn(*a, **k)
        MEM.append({"stage": label, "rss_before_gb": round(before, 3), "peak_gb": round(_kb("VmHWM:"), 3),
                    "rss_after_gb": round(_kb("VmRSS:"), 3)})
        print("mem", MEM[-1], flush=True)
        return res
    return run
for fn_name in ("fit_colors", "seed_new_geometry", "reconstruct_selected", "select_removed", "changed_region",
                "replay_views", "optimise_merged", "unseen_pixels", "unsupported_new", "rasterize"):
    if fn_name != "rasterize":
        setattr(SU, fn_name, _wrap(getattr(SU, fn_name), fn_name))
print("mem start", _kb("VmRSS:"), flush=True)
cfg = UpdateConfig.preset("cpu", **over).model_copy(update={"max_side": tcfg.max_side})
t = time.time()
r = update_scene(ref, frames, masks, cfg, reference_cameras=ref_cams, progress=False)
print("update", round(time.time() - t), "s", r.info.get("unsupported_new"), flush=True)
held = [i for i in range(len(inf)) if i % 5 == 0]
from oscd_core.update.masks import resize_mask
hv = [(inf[i][1], inf[i][2], resize_mask(gt.get(inf[i][0], np.zeros((1, 1), bool)), inf[i][2].width, inf[i][2].height)) for i in held]
HELD = EU.image_scores(r.gaussians, hv, "numba", False)
print("held-out", HELD, r.seconds, flush=True)
g = r.gaussians
unseen_all = unseen_pixels(ref, [c for _, c in frames], ref_cams)
hull = [changes_hull(cam, EU.round_changes(scene)) for cam in ref_cams]
unseen = [u & ~h for u, h in zip(unseen_all, hull)]
rv = [(im, cam) for _, im, cam in ref_views]
base = EU._pooled_psnr(ref, rv, [unseen], "numba")[0]

src_ids = ref.ids.numpy(); ids = g.ids.numpy()
is_new = ~np.isin(ids, src_ids)
pos = {int(k): j for j, k in enumerate(src_ids)}
ri = np.array([pos[int(k)] for k in ids[~is_new]])

def variant(reset_color=False, reset_geometry=False, drop_new=False, restore_removed=False):
    parts = {f: getattr(g, f).detach().clone() for f in ("means", "log_scales", "quats", "opacity_logits", "sh")}
    kept = torch.from_numpy(~is_new)
    if reset_color:
        k = min(ref.sh.shape[1], parts["sh"].shape[1])
        parts["sh"][kept, :k] = ref.sh[torch.from_numpy(ri), :k]
    if reset_geometry:
        for f in ("means", "log_scales", "quats", "opacity_logits"):
            parts[f][kept] = getattr(ref, f)[torch.from_numpy(ri)]
    h = Gaussians(**parts, ids=g.ids.clone())
    if drop_new:
        h = h.select(kept)
    if restore_removed:
        gone = ~np.isin(src_ids, ids)
        h = Gaussians.concat([h, ref.select(torch.from_numpy(gone))])
    return h

rows = {}
for label, kw in {"full": {}, "colour reset": {"reset_color": True}, "geometry reset": {"reset_geometry": True},
                  "no new": {"drop_new": True}, "removed back": {"restore_removed": True},
                  "colour+geometry reset, no new": {"reset_color": True, "reset_geometry": True, "drop_new": True}}.items():
    p = EU._pooled_psnr(variant(**kw), rv, [unseen], "numba")[0]
    rows[label] = round(base - p, 3)
    print(name, label, rows[label], flush=True)
# per survey view: fading pixels and dB
per = []
for (im, cam), u in zip(rv, unseen):
    if u.sum() < 50:
        continue
    a = EU._render(ref, cam, "numba"); b = EU._render(g, cam, "numba")
    per.append({"pixels": int(u.sum()), "db": round(psnr(a[u], im[u]) - psnr(b[u], im[u]), 3)})
doc = {"heldout": HELD, "seconds": r.seconds, "memory": MEM, "scene": name, "overrides": over, "fading_db": rows, "pixels": int(sum(u.sum() for u in unseen)),
       "per_view": per, "info": r.info}
out.write_text(json.dumps(doc, indent=1, default=float))
print(json.dumps(per))
