"""The single-writer lock of a site: at most one process writes a site at a time.

A lock is a small JSON file (holder pid, host, owner such as a Prefect flow-run id,
time) held with an exclusive `flock`. The kernel drops the flock when the holder dies,
even by SIGKILL, so a dead writer never blocks the site; a lock file whose recorded
pid is dead on this host is reported as stale and taken over. A second writer gets a
`StoreError` naming the holder.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import time
from pathlib import Path

from oscd_core.errors import StoreError

log = logging.getLogger(__name__)


def pid_alive(pid: int) -> bool:
    """True when `pid` runs on this host (zombies count as dead)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
        return state not in ("Z", "X")
    except OSError:
        return True


class SiteLock:
    """An exclusive, re-entrant (within one object) writer lock on one site.

    Use as a context manager or call `acquire()` / `release()`."""

    def __init__(self, path: str | Path, site: str, owner: str | None = None):
        self.path = Path(path)
        self.site = site
        self.owner = owner
        self._fd: int | None = None
        self._depth = 0

    @property
    def held(self) -> bool:
        return self._fd is not None

    def holder(self) -> dict | None:
        """The recorded holder of the lock file, or None when free or unreadable."""
        try:
            text = self.path.read_text()
        except OSError:
            return None
        try:
            info = json.loads(text) if text.strip() else None
        except json.JSONDecodeError:
            return None
        return info if isinstance(info, dict) else None

    def acquire(self, owner: str | None = None) -> "SiteLock":
        if owner is not None:
            self.owner = owner
        if self._fd is not None:
            self._depth += 1
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                info = self.holder() or {}
                if info and info.get("host") == socket.gethostname() and not pid_alive(int(info.get("pid", -1))):
                    # The flock is held by a process that inherited the holder's descriptor
                    # (e.g. a forked child) although the recorded holder is dead.
                    raise StoreError(
                        f"site {self.site!r} is locked by a child of dead process {info.get('pid')} "
                        f"({self.path}); stop the leftover process or delete the lock file")
                raise StoreError(self._busy_message(info)) from None
            # The file may have been replaced between open and flock: make sure we hold
            # the lock on the file that is at `path` now.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            previous = self.holder()
            if previous and previous.get("pid") and previous.get("host") == socket.gethostname() \
                    and not pid_alive(int(previous["pid"])):
                log.warning("site %s: taking over the stale lock of dead process %s (owner %s)",
                            self.site, previous.get("pid"), previous.get("owner"))
            info = {"site": self.site, "pid": os.getpid(), "host": socket.gethostname(),
                    "owner": self.owner, "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
            os.fsync(fd)
            self._fd, self._depth = fd, 1
            return self
        raise StoreError(f"could not take the lock {self.path} of site {self.site!r}: it keeps being "
                         "replaced; check for another writer")

    def _busy_message(self, info: dict) -> str:
        who = (f"process {info.get('pid')} on {info.get('host')}"
               + (f" (owner {info['owner']})" if info.get("owner") else "")
               + (f" since {info['since']}" if info.get("since") else "")) if info else "another process"
        return (f"site {self.site!r} is being written by {who}; wait for that round to finish "
                f"(only one writer per site), or stop it if it hung")

    def release(self) -> None:
        if self._fd is None:
            return
        self._depth -= 1
        if self._depth > 0:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> "SiteLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown
        try:
            while self._fd is not None:
                self.release()
        except Exception:
            pass
