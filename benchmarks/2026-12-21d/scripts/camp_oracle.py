"""3-round dev s11 campaign where each round's update moves the removed surveyed Gaussians of every
GT-moved object by its GT motion (an oracle of the relocation step; wip/relocate branch).
camp_oracle.py OUT NAME"""
import json, os, shutil, sys, time
from pathlib import Path
import numpy as np, torch
from scipy.spatial import cKDTree
from dataclasses import replace
from flows.commands.campaign import prefect_env
from flows.commands.update import _survey_template
from flows.demo import DEMO_PRESETS, run_rounds
from oscd_core.synthetic import cached_site
from oscd_core.gaussians import Gaussians
from oscd_core.gaussians import typical_spacing as _spacing
from oscd_core.update.relocate import _turn
import oscd_core.update.scene_update as SU

out, name = Path(sys.argv[1]).resolve(), sys.argv[2]
p = DEMO_PRESETS["dev"]
prefect_env(str(out / "surveyed"))
site_dir = cached_site(os.environ.get("CAMP_PRESET", "bench_indoor_ff"), int(os.environ.get("CAMP_SEED", "11")), rounds=3, cache_dir=out / "site")
manifest = json.loads((site_dir / "manifest.json").read_text())
calls = {"n": 0}
log = []

def oracle(reference, removed, new, images, cameras, targets, extent, config, next_id):
    calls["n"] += 1
    k = calls["n"]
    rm = reference.means.numpy().astype(np.float64)
    eps = config.relocate_link * _spacing(rm)
    moved_ids = []
    for c in manifest["rounds"][k - 1]["changes"]:
        if c["kind"] != "moved":
            continue
        lo = np.array(c["box_before"]["min"]) - 0.02; hi = np.array(c["box_before"]["max"]) + 0.02; lo[2] = 0.02
        rows = np.flatnonzero(((rm >= lo) & (rm <= hi)).all(1) & removed.numpy())
        if len(rows) < 50:
            log.append({"round": k, "object": c["object_name"], "rows": int(len(rows)), "moved": False}); continue
        ctr = (np.array(c["box_before"]["min"]) + np.array(c["box_before"]["max"])) / 2
        R = _turn(np.array([0, 0, 1.0]), np.radians(c["params"]["yaw_delta_deg"]))
        t = ctr + np.array(c["params"]["translation"]) - R @ ctr
        moved = reference.select(torch.as_tensor(rows)).transformed(R, t)
        d, _ = cKDTree(moved.means.numpy().astype(np.float64)).query(new.means.numpy().astype(np.float64))
        rest = new.select(torch.as_tensor(d > eps))
        moved = replace(moved, ids=torch.arange(next_id, next_id + len(moved), dtype=torch.int64))
        next_id += len(moved)
        moved_ids.append(moved.ids.numpy())
        log.append({"round": k, "object": c["object_name"], "rows": int(len(rows)), "dropped_new": int((d <= eps).sum()), "moved": True})
        new = Gaussians.concat([rest, moved])
    print("oracle round", k, log[-3:], flush=True)
    return new, [], (np.concatenate(moved_ids) if moved_ids else np.zeros(0, np.int64)), next_id

SU.relocate_moved = oracle
template = _survey_template(site_dir, out, "bench-site", p["train"])
store = out / name
if store.exists():
    shutil.rmtree(store)
shutil.copytree(template, store, ignore=shutil.ignore_patterns(".locks", ".prefect"))
t = time.time()
rows = run_rounds(site_dir, store, "bench-site", p["change"], p["refine_steps"], update=True,
                  update_preset={"preset": "cpu"}, echo=print)
doc = {"name": name, "oracle": log, "rows": rows, "seconds": time.time() - t}
Path(f"/work/exp/s16/camp_{os.environ.get('CAMP_PRESET', 'bench_indoor_ff')}_{name}.json").write_text(json.dumps(doc, indent=1, default=float))
for r in rows:
    e = r.get("errors") or {}
    print(name, r["round"], r["f1"], r["f1_online"], e.get("precision"), e.get("recall"), r["stale_rate"], r.get("stale_far_rate"), r["update_psnr"], r["update_s"])
