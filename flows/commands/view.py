"""`oscd view SITE`: the site's splat in the browser, the round's changed Gaussians highlighted.

Thin CLI over `flows.viewer.SiteViewer` (viser); prints the URL and serves until Ctrl-C.
"""

from __future__ import annotations

import time
from typing import Optional

import typer

from flows.commands.campaign import STORE_OPT, _open_site, campaign_root


def view(site: str = typer.Argument(..., help="site id"),
         round: Optional[int] = typer.Option(None, "--round", help="the site as round N left it (default: latest)"),
         port: int = typer.Option(8080, "--port", help="HTTP port (the next free one if taken)"),
         host: str = typer.Option("127.0.0.1", "--host", help="interface to listen on (0.0.0.0: every one)"),
         store: Optional[str] = STORE_OPT) -> None:
    """Browse the site's splat (WebGL), the round's changed Gaussians in magenta, a round selector."""
    from flows.viewer import SiteViewer

    viewer = SiteViewer(_open_site(campaign_root(store), site), round=round, host=host, port=port)
    typer.echo(f"viewing site {site}, round {viewer.round}: {viewer.url}  (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("view")(view)
