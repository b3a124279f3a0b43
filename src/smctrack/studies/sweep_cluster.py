"""A sweep's chunks on a Dask distributed cluster: the connection (with a hard deadline), the
chunks submitted and gathered as they finish, a cluster that goes away mid-sweep reported in one
line (:class:`ClusterLost`), Dask's own log noise kept quiet."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from concurrent.futures import CancelledError
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .sweep_plan import SweepPlan


class SchedulerError(ValueError, ConnectionError):
    """The Dask scheduler cannot be reached, or has no workers."""


class ClusterLost(RuntimeError):
    """The Dask cluster went away mid-sweep: the scheduler's connection was lost, no worker was
    left for ``scheduler_timeout`` seconds, or a chunk killed every worker that ran it.  The
    finished chunks are on disk (``--resume`` keeps them); the message says how many."""


#: seconds between two looks at a Dask cluster while a sweep waits for its chunks
CLUSTER_POLL_S = 0.5


def connect_scheduler(address: str, timeout: float = 10.0):
    """A ``distributed.Client`` of the Dask scheduler at ``address`` with at least one worker.

    :class:`SchedulerError` (one line) when nothing answers within ``timeout`` seconds, when what
    answers is not a Dask scheduler, or when no worker joins within ``timeout``.  The connection
    is made in a thread with a hard deadline: a server that accepts the connection and then stays
    silent cannot hang the sweep.
    """
    import threading

    try:
        from distributed import Client
    except ImportError:
        raise ImportError(
            "--scheduler needs Dask distributed: pip install 'smctrack[distributed]'"
        ) from None
    got: dict[str, Any] = {}

    def connect():
        try:
            got["client"] = Client(address, timeout=timeout)
        except BaseException as exc:  # noqa: BLE001 - reported to the caller below
            got["error"] = exc

    thread = threading.Thread(target=connect, name="smctrack-dask-connect", daemon=True)
    thread.start()
    thread.join(timeout + 5.0)
    err = got.get("error")
    if "client" not in got:
        if err is None or isinstance(err, OSError | TimeoutError):
            raise SchedulerError(
                f"cannot connect to the Dask scheduler {address} within {timeout:g} s"
            ) from None
        raise SchedulerError(
            f"{address} does not answer as a Dask scheduler ({type(err).__name__})"
        ) from None
    client = got["client"]
    try:
        client.wait_for_workers(1, timeout=timeout)
    except TimeoutError:
        client.close()
        raise SchedulerError(
            f"the Dask scheduler {address} has no workers (none joined within {timeout:g} s)"
        ) from None
    return client


def _run_distributed(
    plan: SweepPlan,
    todo,
    scheduler,
    finish,
    timeout: float,
    compute: Callable[[SweepPlan, list[int]], list[dict]],
) -> None:
    """``compute(plan, runs)`` of each chunk ``(ci, runs)`` of ``todo`` on the cluster
    ``scheduler`` (an address or a ``distributed.Client``), ``finish(ci, rows)`` as each ends."""
    from distributed import Client

    own = not isinstance(scheduler, Client)
    if own:
        client = connect_scheduler(scheduler, timeout)
    else:
        client = scheduler
        try:
            client.wait_for_workers(1, timeout=timeout)
        except TimeoutError:
            addr = client.scheduler.address if client.scheduler is not None else "?"
            raise SchedulerError(
                f"the Dask scheduler {addr} has no workers (none joined within {timeout:g} s)"
            ) from None
    futures = {}
    try:
        with _quiet_cluster():
            futures = {client.submit(compute, plan, list(c), pure=False): ci for ci, c in todo}
            try:
                _gather_chunks(client, futures, finish, timeout)
            except (OSError, RuntimeError, CancelledError) as exc:
                from distributed.comm import CommClosedError

                lost = isinstance(exc, CommClosedError | CancelledError)
                if isinstance(exc, ClusterLost) or not (lost or client.status != "running"):
                    raise  # (a chunk's own error, or the sweep's)
                raise ClusterLost(
                    f"lost the connection to the Dask scheduler {_scheduler_address(client)} "
                    "mid-sweep"
                ) from None
    finally:
        if futures and client.status == "running":
            with _quiet_cluster(), contextlib.suppress(Exception):  # (the cluster may be gone)
                client.cancel(list(futures))
        if own:
            close_client(client, timeout)


def close_client(client, timeout: float) -> None:
    """Close a ``distributed.Client`` within about ``timeout`` seconds, quietly (its scheduler
    may be gone)."""
    with _quiet_cluster(), contextlib.suppress(Exception):
        client.close(timeout=timeout)


def _gather_chunks(client, futures: dict, finish, timeout: float) -> None:
    """``finish(chunk, rows)`` for each future as it completes.  Dask waits for a worker
    forever: :class:`ClusterLost` when none is left for ``timeout`` seconds, or a chunk killed
    every worker that ran it; a lost scheduler raises Dask's errors (``CancelledError``,
    ``CommClosedError``), which :func:`_run_distributed` reports as :class:`ClusterLost`."""
    from distributed import wait
    from distributed.scheduler import KilledWorker

    addr = _scheduler_address(client)
    pending = set(futures)
    alone_since: float | None = None
    while pending:
        try:
            done, pending = wait(pending, timeout=CLUSTER_POLL_S, return_when="FIRST_COMPLETED")
        except TimeoutError:
            done = set()
        finished = 0
        # (bounded: a finished chunk's rows die with the worker that holds them, and Dask
        # then waits for a worker to compute the chunk again)
        deadline = time.monotonic() + max(CLUSTER_POLL_S, min(timeout, 5.0))
        for fut in done:
            try:
                rows = fut.result(timeout=max(0.05, deadline - time.monotonic()))
            except TimeoutError:
                pending.add(fut)
                continue
            except KilledWorker:
                raise ClusterLost(
                    f"chunk {futures[fut]}: every Dask worker that ran it died ({addr})"
                ) from None
            finish(futures[fut], rows)
            finished += 1
        if finished or not pending:
            alone_since = None
            continue
        if client.status != "running":
            raise CancelledError("scheduler-connection-lost")
        now = time.monotonic()
        alone_since = None if client.nthreads() else (alone_since or now)
        if alone_since is not None and now - alone_since >= timeout:
            raise ClusterLost(
                f"the Dask scheduler {addr} has had no worker for {timeout:g} s "
                "(--scheduler-timeout)"
            )


class _DaskTaskNoise:
    """Drops asyncio's "Task exception was never retrieved" records of Dask's own tasks (an
    ``AllExit`` of a gather whose worker died), which Python logs when it collects the task,
    possibly after the sweep has ended."""

    def filter(self, record) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not (exc is not None and type(exc).__module__.startswith("distributed"))


def _scheduler_address(client) -> str:
    return client.scheduler.address if client.scheduler is not None else "?"


@contextlib.contextmanager
def _quiet_cluster():
    """Dask's and asyncio's log records (a worker or scheduler that dies mid-sweep prints
    reconnection attempts and "Task exception was never retrieved" tracebacks) are dropped
    while the sweep talks to the cluster, and after it if it failed: :class:`ClusterLost` says
    it in one line."""
    import logging

    roots = ("distributed", "asyncio", "tornado")
    names = [n for n in logging.root.manager.loggerDict if n.split(".", 1)[0] in roots]
    loggers = [logging.getLogger(n) for n in {*roots, *names}]  # (each may set its own level)
    levels = [lg.level for lg in loggers]
    aio = logging.getLogger("asyncio")
    if not any(isinstance(f, _DaskTaskNoise) for f in aio.filters):
        aio.addFilter(_DaskTaskNoise())  # (kept: the task may be collected after the sweep)
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    yield  # (after a failure they stay quiet: the client's threads still log the lost
    # connection, "Batched Comm Closed" with a traceback, after the sweep has given up)
    for lg, level in zip(loggers, levels, strict=True):
        lg.setLevel(level)
