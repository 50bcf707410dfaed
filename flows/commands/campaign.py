"""`oscd site|round|history|retry|export|serve|report|demo`: the campaign commands (issue 6).

Thin CLI over the flows of `flows.campaign` and the history queries of `storage`.
Every user error (missing/empty folder, unreadable image, wrong size, unknown site,
a site already being written) is checked before a flow starts and raised as an
`OscdError`, which `flows.cli.main` prints as one line with a non-zero exit.
The campaign root is `--store DIR`, else `$OSCD_STORE`, else `$XDG_DATA_HOME/oscd/campaign`
(`~/.local/share/oscd/campaign`). Prefect runs with zero setup: unless PREFECT_HOME or
PREFECT_API_URL is set, its home (ephemeral server database, cached task results) is
`<store>/.prefect`, so `oscd retry` finds the runs and results of that campaign.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import Optional

import typer

from oscd_core.config import apply_overrides, parse_assignments
from oscd_core.errors import InputError, OscdError, StoreError
from storage.urls import local_state_dir

log = logging.getLogger(__name__)

site_app = typer.Typer(no_args_is_help=True, help="Sites of the campaign: create (reference survey), list.")
round_app = typer.Typer(no_args_is_help=True, help="Inspection rounds: run one, show one.")

STORE_OPT = typer.Option(None, "--store", envvar="OSCD_STORE",
                         help="campaign root (folder or s3:// URL); default $XDG_DATA_HOME/oscd/campaign")


# ---------------------------------------------------------------------------------------
# environment
# ---------------------------------------------------------------------------------------
def store_root(store: Optional[str]) -> str:
    if store:
        return str(store)
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return str(Path(base) / "oscd" / "campaign")


def campaign_root(store: Optional[str]) -> str:
    """The campaign root, with Prefect's environment prepared for it (before Prefect loads)."""
    root = store_root(store)
    prefect_env(root)
    return root


class _DropUserErrors(logging.Filter):
    """Prefect logs a failed run's exception with its traceback; for a user error the CLI
    prints one line instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not isinstance(exc, OscdError)


def prefect_env(root: str) -> None:
    """Zero-setup Prefect for this campaign. Prefect reads its settings from the environment
    when it is first imported; where something imported it already, its settings are
    reloaded here, or it would keep its defaults (a 20 s ephemeral-server start-up timeout,
    the user's own PREFECT_HOME) whatever this sets."""
    if "PREFECT_HOME" not in os.environ and "PREFECT_API_URL" not in os.environ:
        os.environ["PREFECT_HOME"] = str(local_state_dir(root) / ".prefect")
    if os.environ.get("PREFECT_HOME"):
        Path(os.environ["PREFECT_HOME"]).expanduser().mkdir(parents=True, exist_ok=True)
        if "PREFECT_API_URL" not in os.environ:   # a running `oscd server` of this campaign
            from flows.server import recorded_api_url

            url = recorded_api_url(os.environ["PREFECT_HOME"])
            if url:
                os.environ["PREFECT_API_URL"] = url
    os.environ.setdefault("PREFECT_LOGGING_EXTRA_LOGGERS", "oscd_core,storage,tasks,flows")   # in the run logs
    os.environ.setdefault("PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW", "ignore")   # … and quiet outside runs
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    os.environ.setdefault("PREFECT_RESULTS_PERSIST_BY_DEFAULT", "true")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    if "prefect.context" in sys.modules:
        sys.modules["prefect.context"].refresh_global_settings_context()


def _quiet_prefect_tracebacks() -> None:
    flt = _DropUserErrors()
    for name in ("", "prefect", "prefect.flow_runs", "prefect.task_runs"):
        lg = logging.getLogger(name)
        lg.addFilter(flt)
        for h in lg.handlers:
            h.addFilter(flt)


def _flows(root: str):
    prefect_env(root)
    from flows import campaign

    _quiet_prefect_tracebacks()
    return campaign


def _open_site(root: str, site: str):
    from storage import CampaignStore

    return CampaignStore(root).site(site)


def _check_free(site) -> None:
    """StoreError now (before any flow starts) when another flow or process writes the site."""
    from tasks.steps import check_site_free

    check_site_free(site)


DASK_OPT = typer.Option(None, "--dask", help="run the stages on Dask (prefect-dask): 'local' or a scheduler "
                                              "address; GPU stages take one 'GPU' resource each")


def _echo_json(obj, path: Optional[Path] = None) -> None:
    text = json.dumps(obj, indent=1, default=str)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n")
    else:
        typer.echo(text)


def preset_spec(preset: str, sets: list[str] | None, model) -> str | dict:
    """`--PRESET` + `--set KEY=VALUE` options → the flow's parameter (a preset name, or
    {"preset": name, KEY: VALUE, ...}), validated now so a bad setting fails before the flow."""
    over = parse_assignments(sets)
    cfg = apply_overrides(model.preset(preset), over)

    def typed(key: str):   # the validated value ("150" → 150), so the flow's cache key is stable
        node = cfg
        for part in key.split("."):
            node = getattr(node, part)
        return node.model_dump(mode="json") if hasattr(node, "model_dump") else node

    return {"preset": preset, **{k: typed(k) for k in over}} if over else preset


SET_HELP = "override one setting of the preset, SECTION.KEY=VALUE (repeatable)"


def _fmt(v, spec=".3f") -> str:
    return "-" if v is None else format(v, spec) if isinstance(v, float) else str(v)


# ---------------------------------------------------------------------------------------
# site
# ---------------------------------------------------------------------------------------
@site_app.command("create")
def site_create(
    name: str = typer.Argument(..., help="site id (letters, digits, '.', '_', '-')"),
    images: Path = typer.Option(..., "--images", help="folder of the reference survey's images"),
    colmap: Optional[Path] = typer.Option(None, "--colmap", help="COLMAP model of these images (skips SfM)"),
    title: Optional[str] = typer.Option(None, "--title", help="human-readable site name"),
    train: str = typer.Option("cpu", "--train", help="3DGS training preset (cpu, gpu, paper, test)"),
    sets: Optional[list[str]] = typer.Option(None, "--set", help="override a training setting, KEY=VALUE "
                                             "(repeatable), e.g. --set iterations=3000"),
    pose: str = typer.Option("cpu", "--pose", help="pose-index preset (cpu, gpu)"),
    sfm: str = typer.Option("cpu", "--sfm", help="SfM preset (cpu, gpu)"),
    dask: Optional[str] = DASK_OPT,
    store: Optional[str] = STORE_OPT,
) -> None:
    """Create a site and run its reference survey: SfM → 3DGS → pose index → commit."""
    from storage import CampaignStore
    from storage.schema import check_name
    from tasks.steps import check_image_folder

    from oscd_core.recon.train import TrainConfig

    root = campaign_root(store)
    train_spec = preset_spec(train, sets, TrainConfig)
    check_name("site", name)
    check_image_folder(images, "reference images", min_images=3)
    if colmap is not None and not colmap.is_dir():
        raise InputError(f"COLMAP model folder not found: {colmap}")
    campaign = CampaignStore(root)
    if campaign.site_exists(name):
        s = campaign.site(name)
        if 0 in s.completed_rounds():
            raise StoreError(f"site {name!r} already exists in {root} with a reference survey; "
                             "choose another name or run rounds on it (oscd round run)")
        _check_free(s)
    flows = _flows(root)
    runner = flows.dask_task_runner(dask)
    survey = flows.reference_survey.with_options(task_runner=runner) if runner else flows.reference_survey
    out = survey(name, str(images.resolve()), root, colmap=str(colmap.resolve()) if colmap else None,
                                 name=title, sfm=sfm, train=train_spec, pose=pose)
    typer.echo(f"site {name}: reference survey committed ({out['images']} images, {out['gaussians']} Gaussians, "
               f"PSNR {out['psnr_train']:.2f} dB) in {root}")


@site_app.command("list")
def site_list(store: Optional[str] = STORE_OPT, as_json: bool = typer.Option(False, "--json")) -> None:
    """List the sites of the campaign."""
    from storage import CampaignStore

    campaign = CampaignStore(campaign_root(store))
    infos = [campaign.site(s).info() for s in campaign.list_sites()]
    if as_json:
        _echo_json([i.model_dump(mode="json", exclude={"cameras"}) for i in infos])
        return
    for i in infos:
        typer.echo(f"{i.id:20s} {i.name:20s} rounds completed: {i.completed_rounds}")


# ---------------------------------------------------------------------------------------
# rounds
# ---------------------------------------------------------------------------------------
def _default_gt(images: Path) -> Optional[Path]:
    """PASLCD layout: <scene>/inference_scene/images → <scene>/gt_mask."""
    for cand in (images.parent.parent / "gt_mask", images.parent / "gt_mask"):
        if cand.is_dir():
            return cand
    return None


@round_app.command("run")
def round_run(
    site: str = typer.Argument(..., help="site id"),
    images: Path = typer.Option(..., "--images", help="folder of the round's frames (may still be filling with --watch)"),
    watch: bool = typer.Option(False, "--watch", help="consume frames as they arrive until the stop marker, "
                                                       "--count frames or --timeout s without a new frame"),
    stop_marker: str = typer.Option("DONE", "--stop-marker", help="file whose appearance ends a watched round"),
    count: Optional[int] = typer.Option(None, "--count", min=1, help="stop after this many frames"),
    timeout: Optional[float] = typer.Option(None, "--timeout", help="--watch: stop after this many s without a new frame (default 60)"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="ground-truth masks (default: ../../gt_mask when present)"),
    change: str = typer.Option("cpu", "--change", help="change-detection preset (cpu, gpu, paper)"),
    sets: Optional[list[str]] = typer.Option(None, "--set", help=SET_HELP + ", e.g. --set fusion.n_iter=8"),
    refine_steps: Optional[int] = typer.Option(None, "--refine-steps", help="post-refinement steps"),
    no_update: bool = typer.Option(False, "--no-update", help="skip the scene update (the next round then "
                                                              "compares against this round's reference)"),
    update_preset: str = typer.Option("cpu", "--update-preset", help="scene update preset (cpu, gpu, paper)"),
    dask: Optional[str] = DASK_OPT,
    store: Optional[str] = STORE_OPT,
) -> None:
    """Run the next inspection round of a site: online detection → post-refinement → scene update →
    commit + tag."""
    from tasks.steps import check_image_folder, next_round, reference_snapshot, site_camera

    from oscd_core.change import ChangeConfig

    change_spec = preset_spec(change, sets, ChangeConfig)
    root = campaign_root(store)
    s = _open_site(root, site)
    k = next_round(s)
    reference_snapshot(s, k)
    cam = site_camera(s)
    size = (cam.width, cam.height)
    if watch:
        if images.exists():
            check_image_folder(images, "frame", expected_size=size, allow_empty=True)
    else:
        check_image_folder(images, "frame", expected_size=size, min_images=1)
    gt = gt or _default_gt(images)
    if gt is not None and not gt.is_dir():
        raise InputError(f"ground-truth folder not found: {gt}")
    _check_free(s)
    flows = _flows(root)
    runner = flows.dask_task_runner(dask)
    run = flows.inspection_round.with_options(task_runner=runner) if runner else flows.inspection_round
    out = run(site, str(images.resolve()), root, watch=watch, stop_marker=stop_marker,
                                 count=count, timeout=timeout, gt=str(gt.resolve()) if gt else None,
                                 change=change_spec, refine_steps=refine_steps, update=not no_update,
                                 update_preset=update_preset)
    score = f", F1 {out['f1']:.3f}, mIoU {out['miou']:.3f}" if "f1" in out else ""
    typer.echo(f"site {site}: round {out['round']} committed ({out['frames']} frames, "
               f"{out['localised']} localised{score}), tag round-{out['round']:03d}")
    if out.get("update"):
        u = out["update"]
        typer.echo(f"  scene update: −{u['removed']} +{u['added']} Gaussians, {u['adapted']} appearance-adapted, "
                   f"held-out PSNR {_fmt(u.get('psnr_heldout'), '.2f')} dB, {_fmt(u.get('seconds'), '.0f')} s, "
                   f"store +{_fmt(u.get('commit_mib'), '.2f')} MiB")


@round_app.command("show")
def round_show(site: str = typer.Argument(...), round: int = typer.Argument(..., help="round number"),
               as_json: bool = typer.Option(False, "--json"), store: Optional[str] = STORE_OPT) -> None:
    """Show one round: frames, localisation, changed-pixel fractions, metrics, timings."""
    s = _open_site(campaign_root(store), site)
    summary = s.round_summary(round)
    if as_json:
        _echo_json(summary.model_dump(mode="json"))
        return
    m = summary.metrics
    typer.echo(f"site {site} round {round}: {summary.status} ({', '.join(summary.stages)}), {summary.frames} frames, "
               f"{summary.localised} localised, tag {summary.tag or '-'}")
    if "f1" in m:
        typer.echo(f"  F1 {m['f1']:.3f} (online {m.get('f1_online', float('nan')):.3f})  "
                   f"mIoU {m['miou']:.3f} (online {m.get('miou_online', float('nan')):.3f})")
    typer.echo(f"  {'frame':16s} {'localised':>9s} {'online %':>9s} {'refined %':>9s}")
    for f in summary.frame_changes:
        on = None if f.online_fraction is None else 100 * f.online_fraction
        rf = None if f.refined_fraction is None else 100 * f.refined_fraction
        typer.echo(f"  {f.name:16s} {str(f.localised):>9s} {_fmt(on, '.2f'):>9s} {_fmt(rf, '.2f'):>9s}")
    if summary.splat is not None:
        sp = summary.splat
        typer.echo(f"  splat: {sp.gaussians_before} → {sp.gaussians_after} Gaussians (+{sp.added} −{sp.removed} "
                   f"~{sp.modified}), {len(sp.regions)} changed region(s)")
        for r in sp.regions[:10]:
            typer.echo(f"    region at ({', '.join(f'{v:.2f}' for v in r.centroid)}): {r.n_gaussians} Gaussians "
                       f"(+{r.added} −{r.removed} ~{r.modified})")
    upd = m.get("update")
    if upd:
        moved = f", {upd['moved']} moved object(s) kept their surveyed shape" if upd.get("moved") else ""
        typer.echo(f"  scene update: −{upd['removed']} +{upd['added']} Gaussians, {upd['adapted']} "
                   f"appearance-adapted, {upd['reshaped']} reshaped{moved}; held-out {upd.get('heldout')}: PSNR "
                   f"{_fmt(upd.get('psnr_heldout'), '.2f')} dB (before {_fmt(upd.get('psnr_heldout_before'), '.2f')})")
    elif summary.status == "complete":
        typer.echo("  scene update: not run (--no-update)")
    if summary.timings:
        typer.echo(f"  timings: {json.dumps(summary.timings, default=str)}")


# ---------------------------------------------------------------------------------------
# history, retry, export
# ---------------------------------------------------------------------------------------
def print_history_table(rows: list[dict], echo=typer.echo) -> None:
    echo(f"{'round':>5s} {'status':10s} {'frames':>6s} {'localised':>9s} {'F1':>6s} {'mIoU':>6s} {'removed':>7s} "
         f"{'added':>6s} {'adapted':>7s} {'regions':>7s} {'tag':10s} completed")
    for r in rows:
        upd = r.get("added") is not None
        cnt = (lambda key: str(r[key]) if upd else "-")  # noqa: E731
        echo(f"{r['round']:>5d} {r['status']:10s} {r['frames']:>6d} {r['localised']:>9d} {_fmt(r['f1']):>6s} "
             f"{_fmt(r['miou']):>6s} {cnt('removed'):>7s} {cnt('added'):>6s} {cnt('adapted'):>7s} "
             f"{len(r.get('regions') or []) if upd else '-':>7} {r['tag'] or '-':10s} {r['completed'] or '-'}")
    for r in rows:
        for g in (r.get("regions") or [])[:5]:
            lo, hi = g["box_min"], g["box_max"]
            echo(f"  round {r['round']}: changed region {', '.join(f'{v:.2f}' for v in lo)} … "
                 f"{', '.join(f'{v:.2f}' for v in hi)}: +{g['added']} −{g['removed']} ~{g['modified']} Gaussians")


def history(site: str = typer.Argument(..., help="site id"), as_json: bool = typer.Option(False, "--json"),
            store: Optional[str] = STORE_OPT) -> None:
    """The change history of a site: its rounds (with metrics) and its commits."""
    from flows.report import history_rows

    s = _open_site(campaign_root(store), site)
    rows = history_rows(s)
    commits = s.history()
    if as_json:
        _echo_json({"site": site, "info": s.info().model_dump(mode="json", exclude={"cameras"}), "rounds": rows,
                    "commits": [c.model_dump(mode="json") for c in commits]})
        return
    info = s.info()
    typer.echo(f"site {site} ({info.name}): {info.n_gaussians or 0} Gaussians, rounds completed "
               f"{info.completed_rounds}")
    print_history_table(rows)
    typer.echo(f"{len(commits)} commits; latest: {commits[0].message} ({commits[0].written_at:%Y-%m-%d %H:%M})")


def retry(flow_run_id: str = typer.Argument(..., help="id of a failed reference-survey or inspection-round run"),
          store: Optional[str] = STORE_OPT) -> None:
    """Retry a failed flow run in place (same run, its history stays one run); finished stages come from the cache."""
    root = campaign_root(store)
    flows = _flows(root)
    from flows.ops import read_run, retry_in_place

    run, flow_name = read_run(flow_run_id)
    fn = flows.FLOWS.get(flow_name)
    if fn is None:
        raise InputError(f"flow run {flow_run_id} is a {flow_name!r} run; oscd retries only {sorted(flows.FLOWS)}")
    if run.state is not None and run.state.is_completed():
        typer.echo(f"flow run {flow_run_id} ({flow_name}) already completed; nothing to retry")
        return
    if run.state is not None and not run.state.is_final():
        raise InputError(f"flow run {flow_run_id} is {run.state_name}, not finished; retry it once it failed")
    typer.echo(f"retrying {flow_name} run {flow_run_id} ({run.state_name}) in place")
    out = retry_in_place(run, fn, echo=typer.echo)
    if out is not None:
        typer.echo(json.dumps(out, default=str))


def export(site: str = typer.Argument(...), out: Optional[Path] = typer.Argument(None, help="output .ply or .splat"),
           round: Optional[int] = typer.Option(None, "--round", help="scene after round N"),
           fmt: Optional[str] = typer.Option(None, "--format", help="ply | splat (default: OUT's suffix)"),
           highlight_changes: bool = typer.Option(False, "--highlight-changes", help="round N's changes in magenta"),
           ply: Optional[Path] = typer.Option(None, "--ply", help="output .ply (as OUT --format ply)"),
           store: Optional[str] = STORE_OPT) -> None:
    """Export the site's splat (now, or after round N) as 3DGS PLY or .splat (web splat viewers)."""
    from flows.viewer import export_site

    if (out is None) == (ply is None):
        raise InputError("give the output file once: OUT (with --format ply|splat) or --ply FILE")
    typer.echo(export_site(_open_site(campaign_root(store), site), out or ply, "ply" if ply else fmt, round,
                           highlight_changes))


# ---------------------------------------------------------------------------------------
# serve (deployments with cron schedules), report, demo
# ---------------------------------------------------------------------------------------
#: optional keys of a schedule, passed to inspection_round as they are
SCHEDULE_PARAMS = ("round", "count", "stop_marker", "change", "refine_steps", "batch_frames", "update",
                   "update_preset")


def build_deployments(flows, root: str, schedules: list[dict]):
    """One inspection-round deployment per site schedule {site, cron | every (s), images, [watch,
    timeout, gt, …]}; at most one run of a deployment at a time (concurrency_limit=1)."""
    from datetime import timedelta

    deps = []
    for sch in schedules:
        missing = [k for k in ("site", "images") if k not in sch]
        if missing or ("cron" in sch) == ("every" in sch):
            raise InputError(f"schedule {sch} needs site, images and one of cron or every (seconds)")
        params = {"site": sch["site"], "source": str(sch["images"]), "store": root,
                  "watch": bool(sch.get("watch", True)), "timeout": sch.get("timeout", 600.0), "gt": sch.get("gt"),
                  **{k: sch[k] for k in SCHEDULE_PARAMS if k in sch}}
        when = {"cron": sch["cron"]} if "cron" in sch else {"interval": timedelta(seconds=float(sch["every"]))}
        deps.append(flows.inspection_round.to_deployment(name=f"round-{sch['site']}", parameters=params,
                                                         tags=["oscd", f"site:{sch['site']}"], concurrency_limit=1,
                                                         **when))
    return deps


def serve(
    site: Optional[str] = typer.Option(None, "--site", help="site to schedule (with --cron and --images)"),
    cron: Optional[str] = typer.Option(None, "--cron", help="cron schedule, e.g. '0 6 * * 1' (Mondays 06:00)"),
    every: Optional[float] = typer.Option(None, "--every", help="instead of --cron: a round every N seconds"),
    images: Optional[Path] = typer.Option(None, "--images", help="folder the site's frames arrive in"),
    schedules: Optional[Path] = typer.Option(None, "--schedules", help="JSON list of {site, cron, images, ...}"),
    dry_run: bool = typer.Option(False, "--dry-run", help="print the deployments and exit"),
    store: Optional[str] = STORE_OPT,
) -> None:
    """Serve inspection-round deployments on a schedule per site (needs `oscd server` running)."""
    root = campaign_root(store)
    items: list[dict] = []
    if schedules is not None:
        try:
            items = json.loads(Path(schedules).read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read schedules {schedules}: {exc}") from None
    if site or cron or every or images:
        if not (site and (cron or every) and images) or (cron and every):
            raise InputError("give --site, --cron (or --every) and --images together (or --schedules FILE)")
        items.append({"site": site, "images": str(images.resolve()),
                      **({"cron": cron} if cron else {"every": every})})
    if not items:
        raise InputError("nothing to serve: give --site/--cron/--images or --schedules FILE")
    from storage import CampaignStore

    campaign = CampaignStore(root)
    for it in items:
        campaign.site(it["site"])   # unknown site: one clear error now, not at 6 am
    flows = _flows(root)
    deps = build_deployments(flows, root, items)
    for d in deps:
        typer.echo(f"deployment {d.name}: {d.parameters['site']} on {json.dumps([str(s.schedule) for s in d.schedules])}")
    if dry_run:
        return
    from flows.server import healthy

    api = os.environ.get("PREFECT_API_URL")
    if not api or not healthy(api):
        raise InputError(f"no Prefect server answers at {api} (start `oscd server`, or fix PREFECT_API_URL)" if api else
                         "oscd serve needs a running Prefect server (the zero-setup one runs no scheduler): "
                         "start `oscd server` for this campaign first, or set PREFECT_API_URL")
    typer.echo(f"serving on {api}; Ctrl-C stops (the deployments are paused)")
    from prefect import serve as prefect_serve

    prefect_serve(*deps)


def report(site: str = typer.Argument(...), round: Optional[int] = typer.Option(None, "--round", help="one round (default: all)"),
           out: Path = typer.Option(..., "--out", help="output folder"), store: Optional[str] = STORE_OPT) -> None:
    """Write a static HTML report per round (frames, renders, cues, masks, GT, history plot)."""
    from flows.report import write_report

    s = _open_site(campaign_root(store), site)
    pages = write_report(s, out, rounds=None if round is None else [round])
    for p in pages:
        typer.echo(str(p))
    if pages:   # a link artifact in the Prefect UI, when a server is configured
        from flows.ops import publish_report_link

        publish_report_link(site, pages[0], round)


def demo(
    out: Path = typer.Option(Path("out/demo"), "--out", help="folder of the demo (site, store, report)"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="write per-round metrics as JSON here"),
    preset: str = typer.Option("demo", "--preset", help="demo size: demo (default, ≤10 min on 2 cores) or tiny"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """The embedded demo: a synthetic site, its survey and 2 inspection rounds through Prefect, F1 vs GT, report."""
    from flows.demo import run_demo

    result = run_demo(out, preset=preset, seed=seed, echo=typer.echo, prepare=prefect_env)
    if json_path:
        _echo_json(result, json_path)
        typer.echo(f"wrote {json_path}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.add_typer(site_app, name="site")
    app.add_typer(round_app, name="round")
    app.command("history")(history)
    app.command("retry")(retry)
    app.command("export")(export)
    app.command("serve")(serve)
    app.command("report")(report)
    app.command("demo")(demo)
