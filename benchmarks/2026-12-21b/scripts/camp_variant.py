"""3-round dev s11 campaign with update overrides: camp_variant.py OUT NAME '{json overrides}' [no-update]."""
import json, shutil, sys, time
from pathlib import Path
from flows.commands.campaign import prefect_env
from flows.commands.update import _survey_template
from flows.demo import DEMO_PRESETS, run_rounds
from oscd_core.synthetic import cached_site

out, name, over = Path(sys.argv[1]).resolve(), sys.argv[2], json.loads(sys.argv[3])
update = not (len(sys.argv) > 4 and sys.argv[4] == "no-update")
p = DEMO_PRESETS["dev"]
prefect_env(str(out / "surveyed"))
site_dir = cached_site("bench_indoor_ff", 11, rounds=3, cache_dir=out / "site")
template = _survey_template(site_dir, out, "bench-site", p["train"])
if name == "survey":
    sys.exit(0)
store = out / name
if store.exists():
    shutil.rmtree(store)
shutil.copytree(template, store, ignore=shutil.ignore_patterns(".locks", ".prefect"))
t = time.time()
rows = run_rounds(site_dir, store, "bench-site", p["change"], p["refine_steps"], update=update,
                  update_preset={"preset": "cpu", **over}, echo=print)
doc = {"name": name, "overrides": over, "update": update, "rows": rows, "seconds": time.time() - t}
Path(f"/work/exp/camp_{name}.json").write_text(json.dumps(doc, indent=1, default=float))
for r in rows:
    e = r.get("errors") or {}
    print(name, r["round"], r["f1"], r["f1_online"], e.get("precision"), e.get("recall"), r["stale_rate"], e.get("fp_added"), r["update_psnr"], r["update_s"])
