"""Bounded memory for rounds of any length (issue 13, item 4; METHOD.md §4).

A round's fusion needs every view's cue and sparse blending weights (W and Wᵀ as CSR,
≈ 25 MB per view at 320×240 with `min_weight` 1e-3) for as long as the round lasts:
online steps sample any past frame, refinement samples all of them. `ViewCache` keeps at
most `fusion.hot_views` views' arrays in RAM (least recently used out first) and spills
the others, once each, to a per-round scratch folder (one raw file per view, written
atomically, immutable), from which a view is read back in one read the next time a step
draws it. A spill thread writes them while the next frame is fused (the previous frame's
writes are finished at the next eviction, so which views are in RAM never depends on its
timing) and drops the written pages from the page cache. A view's metadata (name, camera,
sizes, its file) always stays in RAM, so `ChangeState.views` stays a plain list and every
reader of `view.cue` / `view.col` … is unchanged: `ChangeView.__getattr__` reloads the arrays
of a spilled view on first use. The arrays come back bit-identical, so the masks are the same
as with everything in RAM.

Reads are hidden behind compute: the online schedule's draws for the next frame are
known in advance (they depend only on the RNG and the frame count), so `prefetch` reads
the cold views a frame will draw in a background thread while the next frame is
localised, rendered and its cues computed; refinement reads a window of draws ahead.

Pickling: a state whose views never left RAM pickles inline (as before). Once a round has
spilled, pickling first writes the views still only in RAM and then pickles only their
metadata and the scratch folder's path: small, and the folder is kept (not deleted at
exit) because a pickle refers to it. A state unpickled after the folder is gone raises
`ScratchError` at the first view it needs (re-run the online stage); a re-run of the
online stage always starts a fresh folder, so it never overwrites one that a persisted
state refers to.
"""

from __future__ import annotations

import logging
import mmap
import os
import shutil
import tempfile
import threading
import warnings
import weakref
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..errors import OscdError
from ..runtime import release_free_memory

if TYPE_CHECKING:
    from .representation import ChangeView

log = logging.getLogger(__name__)

_POPULATE = getattr(mmap, "MAP_POPULATE", 0)

#: the per-view arrays that are spilled (all other fields are metadata, kept in RAM)
ARRAYS = ("cue", "crow", "col", "val", "crow_t", "col_t", "val_t", "guide")
_ALIGN = 8
#: at most this many views' writes in flight (their arrays stay in RAM until written)
_MAX_WRITING = 8


class ScratchError(OscdError):
    """The scratch folder of a round's views cannot be written or read back."""


def view_nbytes(view: "ChangeView") -> int:
    """Bytes of a view's arrays (what it costs in RAM when hot, on disk when spilled)."""
    return int(sum(getattr(view, a).numel() * getattr(view, a).element_size() for a in ARRAYS))


def default_scratch_root() -> Path:
    """$OSCD_SCRATCH, else the system temporary folder."""
    return Path(os.environ.get("OSCD_SCRATCH") or tempfile.gettempdir())


class ViewCache:
    """The hot views of one round (an LRU of at most `capacity` views' arrays; 0: all in
    RAM, nothing spilled) and the round's scratch folder, created under `root` at the first
    spill."""

    def __init__(self, capacity: int = 0, root: str | Path | None = None):
        self.capacity = int(capacity)
        self.root = None if root is None else str(root)
        self.folder: Path | None = None
        self.stats = {"spilled": 0, "loads": 0, "prefetched": 0, "bytes_written": 0, "bytes_read": 0}
        self._next = 0
        # weak: the views hold their cache, so a strong link back would make a cycle, and the
        # scratch folder (GBs for a long round) would wait for the garbage collector after the
        # round's state is dropped; this way it goes with the last view
        self._hot: OrderedDict[int, weakref.ref] = OrderedDict()
        self._pending: dict[int, Future] = {}
        self._pool: ThreadPoolExecutor | None = None
        # spilled views being written by the spill thread: key -> (future, view, kept in RAM until then)
        self._writing: dict[int, tuple[Future, weakref.ref, int]] = {}
        self._generation = 0          # frames begun (`begin_frame`): the writes of one frame share one
        self._writer: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._heap_freed = 0          # heap-backed views evicted since the last release_free_memory
        self._finalizer: weakref.finalize | None = None

    # -- registration and recency --------------------------------------------------------
    def register(self, view: "ChangeView") -> None:
        """Take `view` (its arrays in RAM) into this cache as the most recently used."""
        view._cache, view._key = self, self._next
        view._nbytes = view_nbytes(view)
        self._next += 1
        self.touch(view)

    def begin_frame(self) -> None:
        """A new frame joins the round: writes submitted from now on may still be in flight
        while it is fused; the earlier frames' are finished at its first eviction."""
        self._generation += 1

    def touch(self, view: "ChangeView") -> None:
        """Mark `view` (hot) as just used; spill the least recently used beyond capacity."""
        self._hot[view._key] = weakref.ref(view)
        self._hot.move_to_end(view._key)
        if self.capacity > 0:
            while len(self._hot) > self.capacity:
                _, ref = self._hot.popitem(last=False)
                old = ref()
                if old is not None:
                    self._evict(old)

    def release(self, view: "ChangeView") -> None:
        """Spill `view` now (it will not be drawn soon), before the LRU would evict a view
        that will be; no-op without a capacity or when it is not hot."""
        if self.capacity > 0 and self._hot.pop(view._key, None) is not None:
            self._evict(view)

    @property
    def n_hot(self) -> int:
        return len(self._hot)

    def hot_bytes(self) -> int:
        return int(sum(v._nbytes for v in self._live()))

    def _live(self) -> list["ChangeView"]:
        return [v for v in (r() for r in self._hot.values()) if v is not None]

    # -- disk ----------------------------------------------------------------------------
    def _ensure_folder(self) -> Path:
        if self.folder is None:
            root = Path(self.root) if self.root else default_scratch_root()
            try:
                root.mkdir(parents=True, exist_ok=True)
                self.folder = Path(tempfile.mkdtemp(prefix="oscd-views-", dir=root))
            except OSError as exc:
                raise ScratchError(f"cannot create a scratch folder for the round's views under {root}: "
                                   f"{exc.strerror or exc}; set fusion.scratch_dir (or $OSCD_SCRATCH) to a "
                                   "writable folder") from exc
            # removed when the cache goes (or at exit) unless a pickle refers to it
            self._finalizer = weakref.finalize(self, shutil.rmtree, str(self.folder), True)
            log.info("round views spill to %s (%d hot views in RAM)", self.folder, self.capacity)
        return self.folder

    @staticmethod
    def _write_file(folder: Path, key: int, name: str, nbytes: int, arrays: list) -> tuple[str, list, int]:
        """Write one view's arrays to `folder` atomically (in the spill thread). Its pages
        leave the page cache once on disk (fdatasync + POSIX_FADV_DONTNEED), so a long round's
        tens of GB of spilled views do not crowd the machine's memory; on this project's 2-core
        machine such a write also took 10 ms of CPU per 24 MB view against 34 ms through the
        cache."""
        path = folder / f"{key:07d}.bin"
        tmp = folder / f".{key:07d}.tmp"
        layout, off = [], 0
        try:
            with open(tmp, "wb") as f:
                for a_name, t in arrays:
                    a = np.ascontiguousarray(t.numpy())
                    f.write(memoryview(a).cast("B"))
                    pad = (-a.nbytes) % _ALIGN
                    if pad:
                        f.write(b"\0" * pad)
                    layout.append((a_name, a.dtype.str, int(a.size), off))
                    off += a.nbytes + pad
                f.flush()
                os.fdatasync(f.fileno())
                if hasattr(os, "posix_fadvise"):
                    os.posix_fadvise(f.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
            os.replace(tmp, path)
        except OSError as exc:
            try:
                tmp.unlink()
            except OSError:
                pass
            raise ScratchError(f"cannot spill view {name!r} ({nbytes / 1e6:.1f} MB) to the scratch "
                               f"folder {folder}: {exc.strerror or exc}; free space there or point "
                               "fusion.scratch_dir (or $OSCD_SCRATCH) to a disk with room (about that much per "
                               "frame of the round)") from exc
        return str(path), layout, off

    def _submit(self, view: "ChangeView") -> Future:
        """Start writing `view` in the spill thread (its arrays stay in RAM until `drain`)."""
        folder = self._ensure_folder()
        if len(self._writing) >= _MAX_WRITING:
            self.drain()
        if self._writer is None:
            self._writer = ThreadPoolExecutor(1, thread_name_prefix="oscd-spill")
        arrays = [(a, getattr(view, a)) for a in ARRAYS]
        fut = self._writer.submit(self._write_file, folder, view._key, view.name, view._nbytes, arrays)
        # the view weakly (it holds this cache); the write holds its arrays
        self._writing[view._key] = (fut, weakref.ref(view), self._generation)
        self.stats["spilled"] += 1
        return fut

    def drain(self, before: int | None = None) -> None:
        """Finish the writes in flight (those of frames before frame number `before`, when
        given): each view's file is recorded, and a view that is not hot again by now leaves
        RAM. A failed write raises its ScratchError here (the view keeps its arrays)."""
        for key in list(self._writing):
            fut, ref, gen = self._writing[key]
            if before is not None and gen >= before:
                continue
            path, layout, off = fut.result()
            del self._writing[key]
            view = ref()
            if view is None:
                continue
            view._file, view._layout, view._file_bytes = path, layout, off
            self.stats["bytes_written"] += off
            if key not in self._hot:
                self._drop(view)

    def write_now(self, view: "ChangeView") -> None:
        """Write `view` now (pickling a view): after any write of it in flight."""
        if view._key not in self._writing:
            self._submit(view)
        self.drain()

    def _evict(self, view: "ChangeView") -> None:
        """`view` leaves the LRU: its arrays go at once when it is on disk, else after the
        spill thread wrote it. The write overlaps the frame's fusion; the writes of earlier
        frames are finished first, so at most one frame's evictions are in RAM beyond the
        capacity (and which views are in RAM does not depend on the writer's timing)."""
        if view._file is not None:
            self._drop(view)
        elif view._key not in self._writing:
            self.drain(before=self._generation)
            self._submit(view)

    def _drop(self, view: "ChangeView") -> None:
        on_heap = not view._mapped
        for name in ARRAYS:
            view.__dict__.pop(name, None)
        view._W = view._WT = None
        view._mapped = False
        if on_heap:
            self._heap_freed += 1
            if self._heap_freed >= max(8, self.capacity // 2):
                # online, a new view's arrays mostly reuse the heap an evicted one freed, but their
                # sizes differ, so over hundreds of frames the kept heap fragments and grows
                release_free_memory()
                self._heap_freed = 0

    def flush(self) -> None:
        """Write every hot view not yet on disk and finish the writes in flight (before
        pickling a spilled round)."""
        for v in self._live():
            if v._file is None and v._key not in self._writing:
                self._submit(v)
        self.drain()

    @staticmethod
    def _read(path: str, nbytes: int) -> np.ndarray:
        """The spilled file mapped read-only with its pages read in (MAP_POPULATE): file
        pages, not heap, so a view that goes cold again gives its memory back at once
        (27 MB heap buffers per read fragmented the heap of a long refinement)."""
        try:
            with open(path, "rb") as f:
                got = os.fstat(f.fileno()).st_size
                if got < nbytes:
                    raise ScratchError(f"the spilled view {path} is truncated ({got} of {nbytes} bytes): re-run "
                                       "the online stage")
                mm = mmap.mmap(f.fileno(), nbytes, flags=mmap.MAP_SHARED | _POPULATE, prot=mmap.PROT_READ)
        except OSError as exc:
            raise ScratchError(f"cannot read the spilled view {path}: {exc.strerror or exc}; the round's scratch "
                               "folder is gone or unreadable: re-run the online stage") from exc
        return np.frombuffer(mm, np.uint8)

    def load(self, view: "ChangeView") -> None:
        """Read a spilled view's arrays back into RAM (from a prefetch when one is pending)."""
        self.drain()
        with self._lock:
            fut = self._pending.pop(view._key, None)
        buf = fut.result() if fut is not None else self._read(view._file, view._file_bytes)
        with warnings.catch_warnings():   # views of a read-only mapping: the fusion only reads them
            warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
            for name, dt, n, off in view._layout:
                a = buf[off:off + n * np.dtype(dt).itemsize].view(dt)
                view.__dict__[name] = torch.from_numpy(a)
        view._mapped = True
        self.stats["loads"] += 1
        self.stats["bytes_read"] += view._file_bytes
        self.touch(view)
        if self._heap_freed:
            # a view the detector built (heap) made room for a mapped one: nothing will reuse
            # its ~27 MB of heap, which the tuned allocator would keep resident
            release_free_memory()
            self._heap_freed = 0

    def prefetch(self, views: list["ChangeView"]) -> None:
        """Read the spilled ones of `views` in a background thread (each at most once, at
        most capacity/4 in flight); reads pending for other views are dropped."""
        cold = list({v._key: v for v in views if v._file is not None and "val" not in v.__dict__}.values())
        cold = cold[: max(1, self.capacity // 4)]
        keys = {v._key for v in cold}
        with self._lock:
            for k in [k for k in self._pending if k not in keys]:
                self._pending.pop(k).cancel()
            if not cold:
                return
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="oscd-prefetch")
            for v in cold:
                if v._key not in self._pending:
                    self._pending[v._key] = self._pool.submit(self._read, v._file, v._file_bytes)
                    self.stats["prefetched"] += 1

    # -- pickling ------------------------------------------------------------------------
    def __getstate__(self):
        if self.folder is not None:
            self.flush()
            if self._finalizer is not None:
                self._finalizer.detach()   # a pickle refers to the folder: keep it
        return {"capacity": self.capacity, "root": self.root, "folder": self.folder, "stats": dict(self.stats),
                "_next": self._next}

    def __setstate__(self, s):
        self.__init__(s["capacity"], s["root"])
        self.folder, self.stats, self._next = s["folder"], s["stats"], s["_next"]
