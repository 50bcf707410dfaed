"""The pipelined online loop (issue 13): the stages of a frame that need only R_ref run in
worker threads ahead of the stage that needs the round's state (METHOD.md §2–§4).

`pipelined(source, stages, consume)` reads `source` and runs `stages[i]` in worker thread i,
each handing its output to the next over a bounded queue (`depth` items), while the calling
thread runs `consume` on each last-stage output, in source order. The online detector puts
the read, localisation and render of R_ref in the worker (`loop.workers`; R_ref is fixed
during a round) and the cues, fusion + mask in `consume` (fusion needs the state of every
earlier frame), so frame k+1 is prepared while frame k is fused: the results are the
sequential loop's, in the same order.
An exception raised by the source or a stage comes out of the generator at that item, after
the results before it; closing the generator early stops the workers.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import cv2
import torch

log = logging.getLogger(__name__)

_END = object()
_POLL_S = 0.05


class _Raised:
    """An exception of the source or of a stage, carried to the consumer in item order."""

    def __init__(self, exc: BaseException):
        self.exc = exc


@contextmanager
def intra_op_threads(n: int):
    """Run the block with `n` intra-op threads in this thread (torch; numba follows torch in
    `render`) and in OpenCV's pool (process-wide: 1 runs its functions serially, so its idle
    workers do not spin beside ours), then restore the previous counts; 0 leaves them alone."""
    if not n:
        yield
        return
    old, old_cv = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(int(n))
    cv2.setNumThreads(0 if n == 1 else int(n))    # OpenCV: 0 = serial
    try:
        yield
    finally:
        torch.set_num_threads(old)
        cv2.setNumThreads(old_cv)


def with_intra_op_threads(results: Iterator, n: int) -> Iterator:
    """`results` consumed with `n` intra-op threads in the calling thread for as long as it
    runs (between its items the caller's code runs with them too); closing this closes it."""
    with intra_op_threads(n):
        try:
            yield from results
        finally:
            close = getattr(results, "close", None)
            if close is not None:
                close()


def pipelined(source: Iterable, stages: Sequence[Callable[[Any], Any]], consume: Callable[[Any], Any],
              depth: int = 1, threads: Sequence[int] | None = None, join_timeout_s: float = 30.0,
              name: str = "oscd-pipeline") -> Iterator[Any]:
    """Yield `consume(stages[-1](…stages[0](item)))` for every item of `source`, in order.

    Worker thread i runs `stages[i]` (worker 0 also iterates `source`, so a frame is read
    ahead too); queues between the threads hold at most `depth` items. `threads[i]`: the
    intra-op threads (torch, and numba through `render`) of worker i, 0 or None to keep the
    process's; `consume` runs in the calling thread with its settings. When the generator is
    closed early, or `consume` raises, the workers stop at their next hand-over (a worker
    blocked inside `source`, e.g. a folder being watched, ends when it yields or ends; the
    threads are daemons and are joined for at most `join_timeout_s`)."""
    if not stages:
        raise ValueError("pipelined: at least one stage")
    stop = threading.Event()
    queues = [queue.Queue(maxsize=max(1, int(depth))) for _ in stages]

    def put(q: queue.Queue, item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def get(q: queue.Queue):
        while not stop.is_set():
            try:
                return q.get(timeout=_POLL_S)
            except queue.Empty:
                continue
        return _END

    def work(i: int) -> None:
        fn, out = stages[i], queues[i]
        it = None
        try:
            n = threads[i] if threads is not None and i < len(threads) else 0
            if n:
                torch.set_num_threads(int(n))   # this thread's intra-op pool (numba follows it in `render`)
            if i == 0:
                it = iter(source)
            while not stop.is_set():
                item = next(it, _END) if i == 0 else get(queues[i - 1])
                if item is _END or isinstance(item, _Raised):
                    put(out, item)
                    return
                if not put(out, fn(item)):
                    return
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer and raised there, in order
            put(out, _Raised(exc))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    workers = [threading.Thread(target=work, args=(i,), name=f"{name}-{i}", daemon=True) for i in range(len(stages))]
    for w in workers:
        w.start()
    try:
        while True:
            try:
                item = queues[-1].get(timeout=1.0)
            except queue.Empty:
                if not workers[-1].is_alive() and queues[-1].empty():
                    raise RuntimeError(f"pipelined: worker {workers[-1].name} ended without a result") from None
                continue
            if item is _END:
                return
            if isinstance(item, _Raised):
                raise item.exc
            yield consume(item)
    finally:
        stop.set()
        for w in workers:
            w.join(join_timeout_s)
            if w.is_alive():
                log.warning("pipelined: worker %s still busy after %.0f s (blocked in its source?); left as a "
                            "daemon thread", w.name, join_timeout_s)
