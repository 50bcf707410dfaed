"""`oscd server`: a Prefect server (API, UI, scheduler) on the campaign's PREFECT_HOME.

The zero-setup ephemeral server that Prefect starts inside each command runs no
scheduler, so deployment schedules never fire there. `oscd server` starts the real one
(`prefect server start`) on 127.0.0.1, waits for its health check, prints its URL and
records it in `<PREFECT_HOME>/oscd-server.json`; while it runs, the other oscd commands of
that campaign (same PREFECT_HOME, no PREFECT_API_URL set) use it, so their runs, artifacts
and events show in its UI.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from oscd_core.errors import InputError

SERVER_FILE = "oscd-server.json"


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def healthy(api_url: str, timeout: float = 2.0) -> bool:
    """True when the Prefect API at `api_url` (…/api) answers its health check."""
    try:
        with urllib.request.urlopen(api_url.rstrip("/") + "/health", timeout=timeout) as r:
            return r.status == 200
    except OSError:
        return False


def recorded_api_url(home: str | Path) -> str | None:
    """The API URL of a running `oscd server` of this PREFECT_HOME (its process alive), else None."""
    path = Path(home).expanduser() / SERVER_FILE
    try:
        doc = json.loads(path.read_text())
        os.kill(int(doc["pid"]), 0)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return doc.get("api_url")


def start_server(home: str | Path, port: int | None = None, host: str = "127.0.0.1",
                 startup_timeout: float = 240.0, env: dict | None = None, log_file: str | Path | None = None):
    """Start `prefect server start` on PREFECT_HOME=`home`; wait until healthy.
    Returns (process, ui_url, api_url); the caller stops the process (`stop_server`)."""
    home = Path(home).expanduser()
    home.mkdir(parents=True, exist_ok=True)
    port = port or free_port(host)
    ui_url, api_url = f"http://{host}:{port}", f"http://{host}:{port}/api"
    if healthy(api_url, 1.0):
        raise InputError(f"a server already answers on {ui_url}; choose another --port")
    full_env = {**os.environ, **(env or {}), "PREFECT_HOME": str(home)}
    full_env.pop("PREFECT_API_URL", None)
    full_env.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    full_env.setdefault("DO_NOT_TRACK", "1")
    out = open(log_file, "ab") if log_file else subprocess.DEVNULL
    proc = subprocess.Popen([sys.executable, "-m", "prefect", "server", "start", "--host", host, "--port", str(port)],
                            env=full_env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + startup_timeout
    while not healthy(api_url, 1.0):
        if proc.poll() is not None:
            raise InputError(f"the Prefect server exited with status {proc.returncode} while starting"
                             + (f" (log: {log_file})" if log_file else ""))
        if time.monotonic() > deadline:
            stop_server(proc)
            raise InputError(f"the Prefect server did not answer on {api_url} within {startup_timeout:g} s")
        time.sleep(0.5)
    (home / SERVER_FILE).write_text(json.dumps({"pid": proc.pid, "ui_url": ui_url, "api_url": api_url}))
    return proc, ui_url, api_url


def stop_server(proc, home: str | Path | None = None, timeout: float = 30.0) -> None:
    """Stop a server started by `start_server` (its whole process group) and forget its URL."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout)
    if home is not None:
        path = Path(home).expanduser() / SERVER_FILE
        try:
            if json.loads(path.read_text()).get("pid") == proc.pid:
                path.unlink()
        except (OSError, ValueError):
            pass
