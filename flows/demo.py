"""`oscd demo` / `make demo`: the embedded end-to-end demonstration (issue 6).

Generates the embedded synthetic site (exact ground truth) with 2 inspection rounds,
runs `reference_survey` and both `inspection_round`s through Prefect (ephemeral local
server, zero setup), prints per-round F1/mIoU against the ground truth and the
history table, and writes the HTML report. Presets say how big the demo is; `demo`
finishes in about 10 minutes on a 2-core CPU.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import Any, Callable

from oscd_core.errors import InputError

log = logging.getLogger(__name__)

SITE_ID = "demo-site"

DEMO_PRESETS: dict[str, dict[str, Any]] = {
    # the default: the synthetic `tiny` room (160×120, 12 + 6 views per round), a short CPU
    # 3DGS schedule, the CPU change detector; 3–5 min on 2 cores (≤ 10 min on a loaded machine)
    "demo": {"synth": "tiny", "capture": {},
             # every training setting pinned here (the unit-test preset of recon may change)
             "train": {"preset": "test", "iterations": 400, "max_side": 96, "sh_degree": 0,
                       "densify_from": 100, "densify_until": 300, "densify_every": 50,
                       "max_gaussians": 20000},
             "change": {"preset": "cpu", "pose": {"min_inliers": 20}}, "refine_steps": 300,
             # the scene update at the scale of a 160x120 site: fewer seeds and new Gaussians
             "update": {"preset": "cpu", "max_new_points": 1500, "selective_max_gaussians": 4000,
                        "selective_iterations": 200, "global_iterations": 60, "selective_steps_per_frame": None,
                        "global_steps_per_frame": None}},
    # the smallest: for tests of the demo command itself
    "tiny": {"synth": "tiny", "capture": {},
             "train": {"preset": "test", "iterations": 150, "max_side": 96, "densify_from": 50,
                       "densify_until": 120, "densify_every": 50, "max_gaussians": 5000},
             "change": {"preset": "cpu", "pose": {"min_inliers": 15}}, "refine_steps": 50,
             "update": {"preset": "cpu", "max_new_points": 500, "selective_max_gaussians": 1500,
                        "selective_iterations": 60, "global_iterations": 20}},
    # the dev suite's own settings (`oscd bench detect` / `oscd bench update`): for
    # `oscd bench campaign --settings dev` on multi-round dev variants (320-px sites)
    "dev": {"synth": "bench_indoor_ff", "capture": {}, "train": "cpu", "change": "cpu", "refine_steps": None,
            "update": "cpu"},
}


def demo_site_config(preset: str):
    from oscd_core.synthetic import get_preset

    p = DEMO_PRESETS[preset]
    base = get_preset(p["synth"])
    if not p["capture"]:
        return base
    return base.model_copy(update={"name": f"{base.name}_{preset}",
                                   "capture": base.capture.model_copy(update=p["capture"])})


def run_rounds(site_dir: Path, store: Path, site_id: str, change, refine_steps: int | None, update: bool = True,
               update_preset: str | dict = "cpu", echo: Callable[[str], None] = print, prefix: str = "",
               total: int | None = None, first_step: int = 3, resurvey_train=None) -> list[dict]:
    """Every inspection round of a synthetic site through `inspection_round` (the survey
    done); per round: F1 / mIoU vs GT, the stale-change rate (pixels flagged on earlier
    rounds' changes only, `oscd_core.eval.campaign`), the update's held-out PSNR and
    counts, seconds, and the store's growth (MiB on disk).

    `resurvey_train` (training settings; a site made with `resurvey`): the ceiling of a scene
    update instead. Round 1 runs against the survey, each round k ≥ 2 against its resurvey
    (the survey retaken on the state round k−1 left), surveyed with these settings as a site
    of its own in the same store (`<site_id>-resurvey-k`, its round 1); no update."""
    from flows import campaign
    from oscd_core.eval.campaign import (added_regions, far_from_changes, round_errors, stale_change_rate,
                                         stale_change_rate_by_kind, stale_regions)
    from oscd_core.io import load_gt_masks
    from oscd_core.synthetic import load_manifest
    from storage import CampaignStore

    manifest = load_manifest(site_dir)
    site = CampaignStore(store).site(site_id)
    rows = []
    update = update and resurvey_train is None
    for i, r in enumerate(manifest["rounds"], start=1):
        step = f"{first_step + i - 1}/{total} " if total else ""
        sid, here = site_id, site
        if resurvey_train is not None and i > 1:
            if "reference_dir" not in r:
                raise InputError(f"{site_dir} has no resurvey of round {i}: generate it with `oscd synth --resurvey`")
            sid = f"{site_id}-resurvey-{i}"
            echo(f"{prefix}{step}resurvey before round {i} → 3DGS → pose index → commit")
            ref = site_dir / r["reference_dir"]
            campaign.reference_survey(sid, str(ref / "images"), str(store), colmap=str(ref / "sparse_gt"),
                                      train=resurvey_train)
            here = CampaignStore(store).site(sid)
        echo(f"{prefix}{step}inspection round {i}: online detection → post-refinement"
             f"{' → scene update' if update else ''} → commit + tag")
        t, size0 = time.perf_counter(), here.disk_bytes()
        res = campaign.inspection_round(sid, str(site_dir / r["inference_dir"] / "images"), str(store),
                                        gt=str(site_dir / r["gt_mask_dir"]), change=change,
                                        refine_steps=refine_steps, update=update, update_preset=update_preset)
        k, kept = i, res["round"]      # the site's round and the store's (a resurvey's site has one round)
        names = [str(n) for n in here.view().frames(kept)["names"]]
        masks = {n: here.masks(kept, j, "refined") for j, n in enumerate(names)}
        upd = res.get("update") or {}
        stale = stale_regions(site_dir, k)
        gt = load_gt_masks(site_dir / r["gt_mask_dir"])
        # round k's errors, also on the pixels that Gaussians earlier updates added render
        added = added_regions(site_dir, k, site.reference_splat(round=k - 1), site.reference_splat(round=0).ids) \
            if k > 1 and update else None
        row = {"round": k, "f1": res.get("f1"), "miou": res.get("miou"), "f1_online": res.get("f1_online"),
               "miou_online": res.get("miou_online"), "frames": res["frames"], "localised": res["localised"],
               "stale_rate": stale_change_rate(masks, stale),
               "stale_far_rate": stale_change_rate(masks, far_from_changes(stale, gt)),
               "stale_by_kind": stale_change_rate_by_kind(masks, site_dir, k),
               "errors": round_errors(masks, gt, stale, added),
               "update_psnr": upd.get("psnr_heldout"), "update_psnr_before": upd.get("psnr_heldout_before"),
               "update_s": upd.get("seconds"), "removed": upd.get("removed"), "added": upd.get("added"),
               "adapted": upd.get("adapted"), "moved": upd.get("moved"),
               "store_growth_mib": round((here.disk_bytes() - size0) / 2 ** 20, 3),
               "seconds": round(time.perf_counter() - t, 1)}
        rows.append(row)
        extra = (f"; update: held-out PSNR {_f(row['update_psnr'], '.2f')} dB (reference "
                 f"{_f(row['update_psnr_before'], '.2f')}), +{row['added']} −{row['removed']} Gaussians, "
                 f"{row['update_s']:.0f} s" if upd else "")
        echo(f"{prefix}    round {k}: F1 {_f(row['f1'])} (online {_f(row['f1_online'])}), mIoU {_f(row['miou'])}, "
             f"stale {100 * row['stale_rate']:.2f} % ({100 * row['stale_far_rate']:.2f} % far from its own changes), "
             f"{row['localised']}/{row['frames']} localised{extra}; "
             f"{row['seconds']:.0f} s, store +{row['store_growth_mib']:.2f} MiB")
    return rows


def run_demo(out: str | Path, preset: str = "demo", seed: int = 0, echo: Callable[[str], None] = print,
             prepare: Callable[[str], None] | None = None, update: bool = True) -> dict:
    """Run the whole demo into `out` (synthetic site, campaign store, report); returns the
    JSON summary `{"rounds": [{round, f1, miou, frames, localised}], "store": path, ...}`."""
    if preset not in DEMO_PRESETS:
        raise InputError(f"unknown demo preset {preset!r}; choose one of {sorted(DEMO_PRESETS)}")
    p = DEMO_PRESETS[preset]
    out = Path(out).resolve()
    store = out / "store"
    t0 = time.perf_counter()
    if prepare is not None:
        prepare(str(store))

    echo(f"[demo] 1/5 synthetic site ({p['synth']}, seed {seed}, 2 rounds) → {out / 'site'}")
    from oscd_core.synthetic import cached_site, load_manifest

    site_dir = cached_site(demo_site_config(preset), seed, rounds=2, cache_dir=out / "site")
    manifest = load_manifest(site_dir)
    echo(f"[demo]     {len(manifest['reference']['views'])} reference views, "
         f"{[len(r['views']) for r in manifest['rounds']]} views per round, "
         f"{[len(r['changes']) for r in manifest['rounds']]} changes per round ({time.perf_counter() - t0:.0f} s)")

    # a fresh campaign each run (Prefect's cache in <store>/.prefect still skips an unchanged survey)
    if (store / SITE_ID).exists():
        shutil.rmtree(store / SITE_ID)
    lock = store / ".locks" / f"{SITE_ID}.lock"
    if lock.exists():
        lock.unlink()
    from flows import campaign

    ref = site_dir / "reference_scene"
    echo("[demo] 2/5 reference survey (COLMAP poses of the site → 3DGS → pose index → commit)")
    t = time.perf_counter()
    survey = campaign.reference_survey(SITE_ID, str(ref / "images"), str(store), colmap=str(ref / "sparse_gt"),
                                       name="embedded synthetic site", train=p["train"])
    echo(f"[demo]     {survey['gaussians']} Gaussians, PSNR train {survey['psnr_train']:.2f} dB, "
         f"held-out {survey['psnr_heldout'] or float('nan'):.2f} dB ({time.perf_counter() - t:.0f} s)")

    rounds = run_rounds(site_dir, store, SITE_ID, p["change"], p["refine_steps"], update=update,
                        update_preset=p["update"], echo=echo, prefix="[demo] ", total=5)
    echo("[demo] 5/5 history and report")
    from flows.commands.campaign import print_history_table
    from flows.report import history_rows
    from flows.report import write_report
    from storage import CampaignStore

    site = CampaignStore(store).site(SITE_ID)
    print_history_table(history_rows(site), echo=echo)
    pages = write_report(site, out / "report")
    seconds = time.perf_counter() - t0
    echo(f"[demo] report: {pages[0]}")
    echo(f"[demo] done in {seconds / 60:.1f} min; store {store}")
    return {"rounds": [{k: row[k] for k in ("round", "f1", "miou", "frames", "localised", "update_psnr", "seconds")}
                       for row in rounds],
            "store": str(store), "site": SITE_ID, "report": str(pages[0]), "seconds": round(seconds, 1),
            "details": rounds}


def _f(v, spec: str = ".3f") -> str:
    return "n/a" if v is None else f"{v:{spec}}"
