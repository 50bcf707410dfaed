"""A 3-round dev campaign with update and detection overrides:
camp_variant4.py OUT NAME '{update overrides}' ['{detection overrides}'].
Env: CAMP_PRESET / CAMP_SEED (default bench_indoor_ff 11), OLD_HOLDOUT=1 (session 14's rule: every
5th frame held out of the update), HOLD_ONE=1 (one frame held out; the rule in tasks.update since
session 15), NO_UPDATE=1 (the campaign without the update). NAME 'survey' only builds the
survey template."""
import json, shutil, sys, time
from pathlib import Path
from flows.commands.campaign import prefect_env
from flows.commands.update import _survey_template
from flows.demo import DEMO_PRESETS, run_rounds
import os
if os.environ.get("OLD_HOLDOUT"):   # session 14's rule: every 5th frame held out
    import tasks.update as TU
    TU.heldout_indices = lambda n, position=4: [] if n < 2 else (list(range(4, n, 5)) or [n - 1])
if os.environ.get("HOLD_ONE"):
    import tasks.update as TU
    TU.heldout_indices = lambda n, every: [] if every <= 0 or n < 2 else [min(every, n) - 1]
from oscd_core.synthetic import cached_site

out, name, over = Path(sys.argv[1]).resolve(), sys.argv[2], json.loads(sys.argv[3])
update = not os.environ.get("NO_UPDATE")
change_over = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
p = DEMO_PRESETS["dev"]
prefect_env(str(out / "surveyed"))
import os as _os
site_dir = cached_site(_os.environ.get("CAMP_PRESET", "bench_indoor_ff"), int(_os.environ.get("CAMP_SEED", "11")), rounds=3, cache_dir=out / "site")
template = _survey_template(site_dir, out, "bench-site", p["train"])
if name == "survey":
    sys.exit(0)
store = out / name
if store.exists():
    shutil.rmtree(store)
shutil.copytree(template, store, ignore=shutil.ignore_patterns(".locks", ".prefect"))
t = time.time()
rows = run_rounds(site_dir, store, "bench-site", {"preset": p["change"], **change_over} if change_over else p["change"], p["refine_steps"], update=update,
                  update_preset={"preset": "cpu", **over}, echo=print)
doc = {"name": name, "overrides": over, "change_overrides": change_over, "update": update, "rows": rows, "seconds": time.time() - t}
Path(f"/work/exp/s15/camp_{_os.environ.get('CAMP_PRESET', 'bench_indoor_ff')}_{name}.json").write_text(json.dumps(doc, indent=1, default=float))
for r in rows:
    e = r.get("errors") or {}
    print(name, r["round"], r["f1"], r["f1_online"], e.get("precision"), e.get("recall"), r["stale_rate"], e.get("fp_added"), r["update_psnr"], r["update_s"])
