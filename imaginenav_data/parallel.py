"""Ordered parallel map over worker processes, with a bounded number of tasks in flight.

Used by ``build-dataset`` and ``collect-demos``: results come back in input order (so outputs do
not depend on the number of workers) and at most ``window`` tasks are pending, so memory stays
flat however long the input is, even when the consumer (the writer) is the slow side.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable, Iterator

_END = object()


def ordered_map(fn: Callable, items: Iterable, workers: int = 1, window: int | None = None,
                initializer: Callable | None = None, initargs: tuple = ()) -> Iterator:
    """``map(fn, items)`` in order; with ``workers > 1`` in fresh worker processes.

    ``initializer(*initargs)`` runs once per worker (and once in this process when
    ``workers == 1``). Workers are started with "spawn": forking a process that already runs
    pyarrow, OpenCV, torch or Mesa threads can deadlock the child.
    """
    if workers <= 1:
        if initializer is not None:
            initializer(*initargs)
        for item in items:
            yield fn(item)
        return
    window = window or 4 * workers
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=initializer, initargs=initargs)
    try:
        it = iter(items)
        pending: deque = deque()
        for item in it:
            pending.append(ex.submit(fn, item))
            if len(pending) >= window:
                break
        while pending:
            res = pending.popleft().result()
            nxt = next(it, _END)
            if nxt is not _END:
                pending.append(ex.submit(fn, nxt))
            yield res
    finally:
        ex.shutdown(wait=True, cancel_futures=True)
