"""`oscd server|runs|changes|diff`: running a campaign on a Prefect server, its flow runs,
and the change history of a site in 3D (issue 15). `oscd retry` and `oscd serve` live in
`flows.commands.campaign`."""

from __future__ import annotations

import os
from typing import Optional

import typer

from .campaign import STORE_OPT, _echo_json, _flows, _open_site, campaign_root


def server(port: int = typer.Option(4200, "--port", help="port on 127.0.0.1 (Prefect's default 4200)"),
           store: Optional[str] = STORE_OPT) -> None:
    """Start a Prefect server (API, UI, scheduler) on the campaign's PREFECT_HOME; print its URL."""
    from oscd_core.errors import InputError

    from flows.server import recorded_api_url, start_server, stop_server

    root = campaign_root(store)
    home = os.environ.get("PREFECT_HOME") or os.path.expanduser("~/.prefect")
    running = recorded_api_url(home)
    if running:
        raise InputError(f"this campaign's Prefect server already runs ({running.removesuffix('/api')})")
    typer.echo(f"starting the Prefect server of {root} (PREFECT_HOME {home}) …")
    proc, ui_url, api_url = start_server(home, port)
    typer.echo(f"Prefect UI: {ui_url}\nAPI: {api_url} — the oscd commands of this campaign use it while it runs; "
               f"elsewhere: export PREFECT_API_URL={api_url}\nCtrl-C stops it.")
    try:
        proc.wait()
    except KeyboardInterrupt:
        pass
    finally:
        stop_server(proc, home)


def runs(site: Optional[str] = typer.Option(None, "--site", help="only this site's runs"),
         failed: bool = typer.Option(False, "--failed", help="only failed or crashed runs"),
         limit: int = typer.Option(50, "--limit", help="at most this many, newest first"),
         as_json: bool = typer.Option(False, "--json"), store: Optional[str] = STORE_OPT) -> None:
    """List the campaign's flow runs: id, site, round, state, started, failed stage."""
    _flows(campaign_root(store))
    from flows.ops import list_runs

    rows = list_runs(site, failed, limit)
    if as_json:
        _echo_json(rows)
        return
    typer.echo(f"{'flow run id':36s} {'flow':17s} {'site':14s} {'round':>5s} {'state':10s} {'started':19s} failed stage")
    for r in rows:
        rnd = "next" if r["round"] is None else str(r["round"])
        typer.echo(f"{r['id']:36s} {r['flow']:17s} {str(r['site']):14s} {rnd:>5s} {r['state'] or '-':10s} "
                   f"{(r['started'] or '-')[:19]:19s} {r['failed_stage'] or '-'}")
    if not rows:
        typer.echo("(no runs)")


def changes(site: str = typer.Argument(..., help="site id"),
            since: int = typer.Option(0, "--since", help="only rounds after round N"),
            near: Optional[str] = typer.Option(None, "--near", help="X,Y,Z: only regions near this point"),
            radius: Optional[float] = typer.Option(None, "--radius", help="with --near: distance to a region's box"),
            as_json: bool = typer.Option(False, "--json"), store: Optional[str] = STORE_OPT) -> None:
    """List every changed 3D region of every round (kind, box, Gaussians, frames that saw it)."""
    from flows.changes import changed_regions, parse_point

    point = parse_point(near) if near is not None else None
    rows = changed_regions(_open_site(campaign_root(store), site), since, point, radius)
    if as_json:
        _echo_json(rows)
        return
    typer.echo(f"{'round':>5s} {'kind':10s} {'Gaussians':>9s} {'box min':>26s} {'box max':>26s} frames")
    for r in rows:
        box = [" ".join(f"{v:8.3f}" for v in r[k]) for k in ("box_min", "box_max")]
        typer.echo(f"{r['round']:>5d} {r['kind']:10s} {r['gaussians']:>9d} {box[0]:>26s} {box[1]:>26s} "
                   f"{', '.join(r['frames']) or '-'}")
    if not rows:
        typer.echo("(no changed regions)")


def diff(site: str = typer.Argument(..., help="site id"), a: int = typer.Argument(..., help="round A (0: the survey)"),
         b: int = typer.Argument(..., help="round B"), as_json: bool = typer.Option(False, "--json"),
         store: Optional[str] = STORE_OPT) -> None:
    """The store's diff of a site between round A and round B (Gaussians, regions, frames, metrics)."""
    from flows.changes import round_diff

    d = round_diff(_open_site(campaign_root(store), site), a, b)
    if as_json:
        _echo_json(d)
        return
    sp = d["splat"]
    typer.echo(f"site {site} round {a} → {b}: {sp['gaussians_before']} → {sp['gaussians_after']} Gaussians "
               f"(+{sp['added']} −{sp['removed']} ~{sp['modified']}), {len(sp['regions'])} changed region(s); "
               f"frames {d['frames'][0]} → {d['frames'][1]}, localised {d['localised'][0]} → {d['localised'][1]}")
    for i, r in enumerate(sp["regions"]):
        typer.echo(f"  region {i}: {r['n_gaussians']} Gaussians (+{r['added']} −{r['removed']} ~{r['modified']}) "
                   f"box {tuple(round(v, 3) for v in r['box_min'])} – {tuple(round(v, 3) for v in r['box_max'])}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("server")(server)
    app.command("runs")(runs)
    app.command("changes")(changes)
    app.command("diff")(diff)
