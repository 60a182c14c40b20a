"""Ray, for work that outgrows one machine: the same tasks `--workers` runs in local processes, one Ray task
each (the optional extra ``carf[ray]``; without it nothing here is imported).

    driver (carf ingest / carf score) ──tasks──▶ Ray workers on any node ──▶ parts / arrays
        └── waits, collects the results, and alone publishes the manifest

A task writes only files no manifest lists yet (ingest: its own Parquet part, under a deterministic name),
so a task that dies and is retried, or a run that stops half-way, leaves the dataset as it was; the
driver publishes once every task has returned. The recordings and the dataset must be paths that every
node sees under the same name (a shared file system; see docs/scale.md).

Addresses: ``local`` starts a Ray instance on this machine for this run, bound to 127.0.0.1 only, and
stops it afterwards; ``auto`` joins the cluster this machine is part of (``ray start`` or RAY_ADDRESS);
anything else is passed to ``ray.init(address=...)`` (``ray://head:10001`` or ``head:6379``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from carf_data.core.errors import CarfError

LOCAL = "local"
RETRIES = 3  # Ray re-runs a task whose worker died this many times before the run fails


def _import_ray():
    try:
        import ray
    except ImportError:
        raise CarfError("--ray needs Ray, which is not installed",
                        hint="pip install 'carf[ray]' (on every node of the cluster)") from None
    return ray


@contextmanager
def connected(address: str, num_cpus: int | None = None) -> Iterator[Any]:
    """Yield the ``ray`` module connected to ``address``; a ``local`` instance started here is stopped on
    exit. If Ray is already initialised in this process (a caller's own ``ray.init``), it is used as is."""
    if address == LOCAL:
        # Ray resolves 127.0.0.1 to this machine's routable address unless clustering is off: keep a
        # local instance on the loopback interface (Ray's own setting for single-machine use).
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    quiet = {"log_to_driver": False, "configure_logging": False}
    try:
        if address == LOCAL:
            ray.init(num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1", **quiet)
        else:
            ray.init(address=address, **quiet)
    except Exception as e:  # Ray raises a bare Exception when a node times out starting up
        raise CarfError(f"cannot start or reach Ray at {address!r}: {e}",
                        hint="check the address (`ray status` on the head node), or pass --ray local") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def run_tasks(ray: Any, fn: Callable[..., Any], tasks: Sequence[tuple], on_done: Callable[[int], None] | None = None,
              retries: int = RETRIES) -> list[Any]:
    """``[fn(*t) for t in tasks]``, one Ray task each (1 CPU); ``on_done(i)`` in completion order, on the
    driver. ``fn`` is pickled by reference, so carf must be importable on every node."""
    remote = ray.remote(num_cpus=1, max_retries=retries)(fn)
    refs = [remote.remote(*t) for t in tasks]
    where = {r: i for i, r in enumerate(refs)}
    results: list[Any] = [None] * len(tasks)
    pending = list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for r in done:
                results[where[r]] = ray.get(r)
                if on_done is not None:
                    on_done(where[r])
    except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.OwnerDiedError) as e:
        for r in pending:
            ray.cancel(r, force=True)
        raise CarfError(f"a Ray worker died mid-task {retries + 1} time(s) ({type(e).__name__}); nothing was "
                        "published", hint="run the same command again: the dataset is as it was") from None
    except BaseException:
        for r in pending:
            ray.cancel(r, force=True)
        raise
    return results
