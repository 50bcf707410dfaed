"""Where a campaign lives: local folders and object-store URLs (s3://, gs://) turned into
icechunk Storage, with their options gathered from the caller and the environment, and
the few listings icechunk itself cannot do (the sites of a campaign, bytes stored).

storage/design.md ("Object stores") says how to point a campaign at S3, MinIO or GCS.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import icechunk

from oscd_core.errors import InputError, StoreError


def is_local(url: str) -> bool:
    return urlparse(url).scheme in ("", "file")


def local_path(url: str) -> str:
    parsed = urlparse(url)
    return parsed.path if parsed.scheme == "file" else url


def local_state_dir(url: str) -> Path:
    """Where a campaign keeps what stays on this host (site locks, Prefect's home): the
    folder itself for a local root, else $XDG_CACHE_HOME/oscd/remote/<hash of the URL>
    (default ~/.cache/...), so two campaigns on one host never share them."""
    if is_local(url):
        return Path(local_path(url))
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "oscd" / "remote" / hashlib.sha1(url.rstrip("/").encode()).hexdigest()[:12]


def _option_names(scheme: str) -> set[str]:
    """What `OSCD_STORAGE_OPTIONS` and `storage_options` may hold: the keyword arguments
    of icechunk's s3_storage / gcs_storage, less bucket and prefix."""
    fn = icechunk.s3_storage if scheme == "s3" else icechunk.gcs_storage
    return set(inspect.signature(fn).parameters) - {"bucket", "prefix"}


_CREDENTIAL_KEYS = {"s3": ("access_key_id", "anonymous", "get_credentials", "from_env"),
                    "gs": ("service_account_file", "service_account_key", "application_credentials",
                           "bearer_token", "anonymous", "get_credentials", "from_env")}


def _truthy(value: str) -> bool:
    return value.strip().lower() in ("1", "true", "yes", "on")


def _env_options() -> dict[str, Any]:
    text = os.environ.get("OSCD_STORAGE_OPTIONS", "").strip()
    if not text:
        return {}
    try:
        opts = json.loads(text)
    except ValueError as exc:
        raise InputError(f"OSCD_STORAGE_OPTIONS is not valid JSON ({exc}); give an object such as "
                         '\'{"region": "eu-west-1"}\'') from None
    if not isinstance(opts, dict):
        raise InputError("OSCD_STORAGE_OPTIONS must be a JSON object of storage options")
    return opts


def _split(url: str) -> tuple[str, str, str]:
    """(scheme, bucket, prefix) of an object-store URL; scheme gcs is spelled gs."""
    parsed = urlparse(url)
    scheme = "gs" if parsed.scheme == "gcs" else parsed.scheme
    bucket, prefix = parsed.netloc, parsed.path.strip("/")
    if not bucket:
        raise StoreError(f"object-store URL {url!r} has no bucket: use {scheme}://BUCKET/PREFIX")
    return scheme, bucket, prefix


def resolve_options(url: str, storage_options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The effective options of an object-store URL (empty for a local path).

    Lowest to highest: `OSCD_STORAGE_OPTIONS` (a JSON object), the standard environment
    variables, `storage_options`. For s3:// URLs, `AWS_ENDPOINT_URL_S3` (or
    `AWS_ENDPOINT_URL`) sets `endpoint_url`; with a custom endpoint (MinIO, Ceph, moto)
    `allow_http` follows its scheme, `force_path_style` defaults to on
    (`OSCD_S3_FORCE_PATH_STYLE=0` turns it off) and the region to `AWS_REGION`,
    `AWS_DEFAULT_REGION` or us-east-1. Without explicit credentials icechunk reads them
    from the environment (AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY/AWS_SESSION_TOKEN, an
    AWS profile or instance role; for gs://, GOOGLE_APPLICATION_CREDENTIALS or the
    default service account). Resolved on every open, so credentials are never pickled."""
    if is_local(url):
        return {}
    scheme, _, _ = _split(url)
    if scheme not in ("s3", "gs"):
        raise StoreError(f"unsupported store URL {url!r}: use a local folder, file://, s3:// or gs://")
    opts = {**_env_options(), **dict(storage_options or {})}
    if scheme == "s3":
        endpoint = opts.get("endpoint_url") or os.environ.get("AWS_ENDPOINT_URL_S3") \
            or os.environ.get("AWS_ENDPOINT_URL")
        if endpoint:
            opts["endpoint_url"] = endpoint
            opts.setdefault("allow_http", endpoint.startswith("http://"))
            opts.setdefault("force_path_style", _truthy(os.environ.get("OSCD_S3_FORCE_PATH_STYLE", "1")))
        region = opts.get("region") or os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
        if region or endpoint:
            opts["region"] = region or "us-east-1"
    if not any(k in opts for k in _CREDENTIAL_KEYS[scheme]):
        opts["from_env"] = True
    unknown = sorted(set(opts) - _option_names(scheme))
    if unknown:
        raise InputError(f"unknown {scheme}:// storage option(s) {', '.join(unknown)}; known: "
                         f"{', '.join(sorted(_option_names(scheme)))}")
    return opts


def storage_for(url: str, storage_options: Mapping[str, Any] | None = None) -> "icechunk.Storage":
    """An icechunk Storage for a local path, a file:// URL, or an s3:// / gs:// URL whose
    options `resolve_options` gathers from `storage_options` and the environment."""
    if is_local(url):
        return icechunk.local_filesystem_storage(local_path(url))
    opts = resolve_options(url, storage_options)
    scheme, bucket, prefix = _split(url)
    make = icechunk.s3_storage if scheme == "s3" else icechunk.gcs_storage
    return make(bucket=bucket, prefix=prefix or None, **opts)


# ---------------------------------------------------------------------------------------
# listing an object store (icechunk has no listing API): boto3, optional (oscd[s3])
# ---------------------------------------------------------------------------------------
def _s3_client(opts: Mapping[str, Any]):
    try:
        import boto3
        from botocore import UNSIGNED
        from botocore.config import Config
    except ImportError:
        raise StoreError("listing an s3:// campaign (site list, sizes) needs boto3: pip install 'oscd[s3]'; "
                         "sites can still be opened by their id") from None
    kwargs = {k2: opts[k1] for k1, k2 in (("endpoint_url", "endpoint_url"), ("region", "region_name"),
                                          ("access_key_id", "aws_access_key_id"),
                                          ("secret_access_key", "aws_secret_access_key"),
                                          ("session_token", "aws_session_token")) if opts.get(k1)}
    config = Config(s3={"addressing_style": "path"} if opts.get("force_path_style") else {},
                    signature_version=UNSIGNED if opts.get("anonymous") else None)
    return boto3.client("s3", config=config, **kwargs)


def _s3_pages(url: str, storage_options: Mapping[str, Any] | None, delimiter: str | None):
    scheme, bucket, prefix = _split(url)
    if scheme != "s3":
        raise StoreError(f"listing a {scheme}:// campaign is not supported; open its sites by id")
    opts = resolve_options(url, storage_options)
    client = _s3_client(opts)
    kwargs = {"Bucket": bucket, "Prefix": f"{prefix}/" if prefix else ""}
    if delimiter:
        kwargs["Delimiter"] = delimiter
    try:
        yield from client.get_paginator("list_objects_v2").paginate(**kwargs)
    except Exception as exc:   # botocore's errors (no bucket, no credentials, endpoint down)
        raise StoreError(f"cannot list {url}: {exc}; check the bucket, the endpoint and the credentials") from None


def object_children(url: str, storage_options: Mapping[str, Any] | None = None) -> list[str]:
    """Names of the immediate "folders" under an s3:// URL (one LIST request per 1000)."""
    out = []
    for page in _s3_pages(url, storage_options, "/"):
        out += [p["Prefix"].rstrip("/").rsplit("/", 1)[-1] for p in page.get("CommonPrefixes", [])]
    return sorted(out)


def object_bytes(url: str, storage_options: Mapping[str, Any] | None = None) -> int:
    """Total size of the objects under an s3:// URL."""
    return sum(o["Size"] for page in _s3_pages(url, storage_options, None) for o in page.get("Contents", []))
