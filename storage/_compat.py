"""Small shims over the Icechunk Python API so the store runs on icechunk 1.x and 2.x.

Icechunk 2 made `commit(..., rebase_with, rebase_tries)` keyword-only, added
`allow_empty`, moved `icechunk.store` to `icechunk.zarr` and sends its console logs
to stderr; everything the store needs goes through the helpers below.
"""

from __future__ import annotations

import logging
import os
from typing import Any
from urllib.parse import urlparse

import icechunk

from oscd_core.errors import StoreError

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


def storage_for(url: str, storage_options: dict[str, Any] | None = None) -> "icechunk.Storage":
    """An icechunk Storage for a local path, a file:// URL or an s3:// URL.

    s3 URLs take `storage_options` as keyword arguments of `icechunk.s3_storage`
    (region, endpoint_url, allow_http, anonymous, ...); credentials come from the
    environment unless given there."""
    opts = dict(storage_options or {})
    parsed = urlparse(url)
    if parsed.scheme in ("", "file"):
        path = parsed.path if parsed.scheme == "file" else url
        return icechunk.local_filesystem_storage(str(path))
    if parsed.scheme == "s3":
        bucket, prefix = parsed.netloc, parsed.path.strip("/")
        if not bucket:
            raise StoreError(f"object-store URL {url!r} has no bucket: use s3://BUCKET/PREFIX")
        if not any(k in opts for k in ("access_key_id", "anonymous", "get_credentials")):
            opts.setdefault("from_env", True)
        return icechunk.s3_storage(bucket=bucket, prefix=prefix or None, **opts)
    if parsed.scheme in ("gs", "gcs"):
        bucket, prefix = parsed.netloc, parsed.path.strip("/")
        if not any(k in opts for k in ("service_account_file", "bearer_token", "anonymous")):
            opts.setdefault("from_env", True)
        return icechunk.gcs_storage(bucket=bucket, prefix=prefix or None, **opts)
    raise StoreError(f"unsupported store URL {url!r}: use a local folder, file://, s3:// or gs://")


def is_local(url: str) -> bool:
    return urlparse(url).scheme in ("", "file")


def local_path(url: str) -> str:
    parsed = urlparse(url)
    return parsed.path if parsed.scheme == "file" else url


ConflictError = getattr(icechunk, "ConflictError", icechunk.IcechunkError)


def create_repository(storage: "icechunk.Storage") -> "icechunk.Repository":
    """Create a repository that icechunk 1.x can still open.

    icechunk 2 writes its own (v2) on-disk format by default, which 1.x cannot read;
    set OSCD_ICECHUNK_SPEC=2 to opt in once every machine of the campaign runs 2.x."""
    if ICECHUNK_MAJOR >= 2:
        spec = int(os.environ.get("OSCD_ICECHUNK_SPEC", "1"))
        return icechunk.Repository.create(storage, spec_version=spec)
    return icechunk.Repository.create(storage)
