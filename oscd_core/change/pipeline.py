"""The pipelined online loop (issue 13): the stages of a frame that need only R_ref run in
threads beside the stage that needs the round's state (METHOD.md §2–§4).

`pipelined(source, stages, consume)` reads `source` in a reader thread and runs the stages of
every item, one after the other, in whichever thread is free first (`workers` worker threads
and the calling thread), the oldest item first, while the calling thread runs `consume` on each
finished item, in source order. The online detector's stages are the localisation, the render
of R_ref and the cues (R_ref is fixed during a round), and `consume` is fusion + mask (it needs
the state of every earlier frame), so the next frames are prepared while frame k is fused and
the work spreads over the cores whatever each stage costs on the machine: the results are the
sequential loop's, in the same order.
An exception raised by the source or a stage comes out of the generator at that item, after
the results before it; closing the generator early stops the threads.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import cv2
import torch

log = logging.getLogger(__name__)

_END = object()
_POLL_S = 0.05


class _Slot:
    """An item read from the source and not yet consumed: its value after `stage` stages, whether
    a thread is running its next stage, and the exception of the source or of a stage, raised by
    the consumer at this item."""

    __slots__ = ("item", "stage", "busy", "exc")

    def __init__(self, item, stage: int = 0, exc: BaseException | None = None):
        self.item, self.stage, self.busy, self.exc = item, stage, False, exc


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
              workers: int = 1, in_flight: int = 3, threads: int = 0, join_timeout_s: float = 30.0,
              name: str = "oscd-pipeline") -> Iterator[Any]:
    """Yield `consume(stages[-1](…stages[0](item)))` for every item of `source`, in order.

    A reader thread iterates `source`, at most `in_flight` items beside the one being consumed.
    An item's stages run one after the other, each by whichever thread is free first: one of
    `workers` worker threads, or the calling thread between its `consume` calls; every thread
    takes the oldest item with a stage to run, and the calling thread consumes the oldest item
    as soon as its stages are done. So the work of a frame spreads over the threads as their
    load allows: no layout to tune per machine. `threads`: the intra-op threads (torch, and
    numba through `render`) of the worker threads, 0 to keep the process's; `consume` and the
    stages the calling thread takes run with its settings. When the generator is closed early,
    or `consume` raises, the threads stop at their next hand-over (the reader, when blocked
    inside `source`, e.g. a folder being watched, ends when it yields or ends; the threads are
    daemons and are joined for at most `join_timeout_s`)."""
    if not stages:
        raise ValueError("pipelined: at least one stage")
    last = len(stages)
    cond = threading.Condition()
    stop = threading.Event()
    slots: deque[_Slot] = deque()     # read and not yet consumed, in source order
    read_done = [False]
    limit = max(1, int(in_flight))

    def take() -> _Slot | None:       # under `cond`: the oldest item with a stage to run
        for s in slots:
            if not s.busy and s.stage < last:
                s.busy = True
                return s
        return None

    def run(s: _Slot) -> None:        # one stage of an item taken by `take`, outside the lock
        try:
            item, stage, exc = stages[s.stage](s.item), s.stage + 1, None
        except BaseException as e:  # noqa: BLE001 - raised by the consumer at this item, in order
            item, stage, exc = None, last, e
        with cond:
            s.item, s.stage, s.exc, s.busy = item, stage, exc, False
            cond.notify_all()

    def read() -> None:
        it = None
        try:
            it = iter(source)
            while True:
                with cond:
                    while len(slots) >= limit and not stop.is_set():
                        cond.wait(_POLL_S)
                if stop.is_set():
                    return
                item = next(it, _END)    # outside the lock: a source may block
                with cond:
                    if item is _END:
                        return
                    slots.append(_Slot(item))
                    cond.notify_all()
        except BaseException as exc:  # noqa: BLE001 - raised by the consumer after the items before it
            with cond:
                slots.append(_Slot(None, stage=last, exc=exc))
        finally:
            with cond:
                read_done[0] = True
                cond.notify_all()
            close = getattr(it, "close", None)
            if close is not None:
                close()

    def work() -> None:
        if threads:
            torch.set_num_threads(int(threads))   # this thread's intra-op pool (numba follows it in `render`)
        while True:
            with cond:
                while True:
                    if stop.is_set() or (read_done[0] and all(x.stage == last for x in slots)):
                        return
                    s = take()
                    if s is not None:
                        break
                    cond.wait(_POLL_S)
            run(s)

    helpers = [threading.Thread(target=read, name=f"{name}-read", daemon=True)]
    helpers += [threading.Thread(target=work, name=f"{name}-{i}", daemon=True) for i in range(max(0, int(workers)))]
    for t in helpers:
        t.start()
    try:
        while True:
            with cond:
                while True:
                    head = slots[0] if slots else None
                    if head is not None and head.stage == last and not head.busy:
                        slots.popleft()
                        cond.notify_all()
                        task = None
                        break
                    if head is None and read_done[0]:
                        return
                    task = take()        # nothing to consume yet: help with a stage
                    if task is not None:
                        break
                    cond.wait(_POLL_S)
            if task is not None:
                run(task)
                continue
            if head.exc is not None:
                raise head.exc
            yield consume(head.item)
    finally:
        stop.set()
        with cond:
            cond.notify_all()
        for t in helpers:
            t.join(join_timeout_s)
            if t.is_alive():
                log.warning("pipelined: thread %s still busy after %.0f s (blocked in its source?); left as a "
                            "daemon thread", t.name, join_timeout_s)
