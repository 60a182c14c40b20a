"""Local parallelism for `--workers N`: N - 1 helper processes plus the calling process, helpers that die
with their parent.

Why the calling process works too: with N helpers the caller sat idle while every helper paid an
interpreter start-up and the imports of carf, polars and pyarrow (~0.6 s of CPU each, measured in
benchmarks/ingest.py); on 2 cores, ``--workers 2`` then spent more CPU than ``--workers 1`` and gained
nothing. Now ``--workers 2`` starts one helper and the caller reads units too: the helpers take the largest
units first (two queued per helper), the caller the smallest, so neither side waits for the other.

Why helpers die with their parent: a helper blocks reading the pool's call queue, whose write end every
helper holds too, so a parent killed with SIGKILL never closes it and the helpers live on (issue 13: 9
of 10 kills). Each helper asks the kernel for SIGKILL when its parent dies (Linux ``PR_SET_PDEATHSIG``)
or, elsewhere, polls its parent id from a daemon thread.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
import types
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from multiprocessing import get_context
from typing import Any

from carf_data.core.errors import CarfError

_PR_SET_PDEATHSIG = 1
_POLL_S = 0.5


def die_with_parent(parent: int) -> None:
    """Make this process exit when ``parent`` exits (a pool initializer: runs first in each helper)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0:
                if os.getppid() != parent:  # the parent died before prctl took effect
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass  # no prctl (an unusual libc): poll instead

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(_POLL_S)
        os._exit(1)

    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=watch, name="carf-parent-watch", daemon=True).start()


@contextmanager
def _bare_main() -> Iterator[None]:
    """While helpers start: hide ``__main__`` from multiprocessing's spawn, which would re-import it in every
    helper (for `carf`, the whole CLI: ~0.45 s of CPU per helper) so that functions defined there unpickle.
    The tasks run here are module-level functions of carf_data, which need no ``__main__``."""
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is not None:
            sys.modules["__main__"] = main


def helper_pool(helpers: int) -> ProcessPoolExecutor:
    """A pool of ``helpers`` spawned processes bound to this one. spawn, not fork: polars' and pyarrow's
    thread pools do not survive a fork."""
    return ProcessPoolExecutor(max_workers=helpers, mp_context=get_context("spawn"), initializer=die_with_parent,
                               initargs=(os.getpid(),))


def run_tasks(fn: Callable[..., Any], tasks: Sequence[tuple], workers: int,
              on_done: Callable[[int], None] | None = None, cost: Sequence[float] | None = None) -> list[Any]:
    """``[fn(*t) for t in tasks]`` on ``workers`` processes (this one included); ``on_done(i)`` is called in
    this process once task i has finished, in completion order. ``fn`` must be importable (a module-level
    function) and its arguments and result picklable.

    ``cost`` (e.g. file sizes) orders the work: the helpers take the costliest tasks first and this process
    the cheapest, so its own task never outlasts the two queued per helper and no helper waits for it."""
    results: list[Any] = [None] * len(tasks)

    def here(i: int) -> None:
        results[i] = fn(*tasks[i])
        if on_done is not None:
            on_done(i)

    if workers <= 1 or len(tasks) <= 1:
        for i in range(len(tasks)):
            here(i)
        return results
    helpers = min(workers - 1, len(tasks) - 1)
    order = sorted(range(len(tasks)), key=lambda i: -cost[i]) if cost is not None else list(range(len(tasks)))
    head, tail = 0, len(order) - 1  # helpers take order[head], this process order[tail]
    pool = helper_pool(helpers)
    pending: dict[Future, int] = {}

    def collect(done: set[Future]) -> None:
        for f in sorted(done, key=pending.__getitem__):
            i = pending.pop(f)
            results[i] = f.result()  # a helper's exception is re-raised here, as in one process
            if on_done is not None:
                on_done(i)

    def refill() -> None:
        nonlocal head
        while len(pending) < 2 * helpers and head <= tail:
            with _bare_main():  # a submit may start a helper (spawn starts them on demand)
                pending[pool.submit(fn, *tasks[order[head]])] = order[head]
            head += 1

    try:
        refill()
        while head <= tail:
            tail -= 1
            here(order[tail + 1])
            collect({f for f in pending if f.done()})
            refill()
        while pending:
            done, _ = wait(pending, return_when="FIRST_COMPLETED")
            collect(done)
    except BrokenProcessPool as e:
        pool.shutdown(wait=False, cancel_futures=True)
        raise CarfError("a helper process died mid-task (killed, or out of memory); nothing was published",
                        hint="run the same command again, with fewer --workers if memory is short") from e
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)  # an error or ^C here: do not wait for the rest
        raise
    pool.shutdown()
    return results
