"""Small shims over the Icechunk Python API so the store runs on icechunk 1.x and 2.x.

Icechunk 2 made `commit(..., rebase_with, rebase_tries)` keyword-only, added
`allow_empty`, moved `icechunk.store` to `icechunk.zarr` and sends its console logs
to stderr; everything the store needs goes through the helpers below.
"""

from __future__ import annotations

import logging
import os
from typing import Any

import icechunk

log = logging.getLogger(__name__)

ICECHUNK_MAJOR = int(str(getattr(icechunk, "__version__", "1")).split(".")[0] or 1)

_logs_quieted = False


def quiet_icechunk_logs() -> None:
    """Silence icechunk's Rust-side warnings (1.x prints them on stdout, which would
    corrupt `--json` output) unless the user asked for logs with ICECHUNK_LOG."""
    global _logs_quieted
    if _logs_quieted or os.environ.get("ICECHUNK_LOG"):
        return
    setter = getattr(icechunk, "set_logs_filter", None)
    if setter is not None:
        try:
            setter("error")
        except Exception:  # pragma: no cover - best effort only
            log.debug("icechunk.set_logs_filter failed", exc_info=True)
    _logs_quieted = True


def commit(session: "icechunk.Session", message: str, metadata: dict[str, Any]) -> str:
    """Commit a writable session; works with both the 1.x and 2.x signatures."""
    return session.commit(message, metadata=metadata)


ConflictError = getattr(icechunk, "ConflictError", icechunk.IcechunkError)


def create_repository(storage: "icechunk.Storage") -> "icechunk.Repository":
    """Create a repository that icechunk 1.x can still open.

    icechunk 2 writes its own (v2) on-disk format by default, which 1.x cannot read;
    set OSCD_ICECHUNK_SPEC=2 to opt in once every machine of the campaign runs 2.x."""
    if ICECHUNK_MAJOR >= 2:
        spec = int(os.environ.get("OSCD_ICECHUNK_SPEC", "1"))
        return icechunk.Repository.create(storage, spec_version=spec)
    return icechunk.Repository.create(storage)
