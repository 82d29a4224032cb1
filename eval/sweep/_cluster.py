"""Dask clusters for sweeps and datasets: a local cluster of N processes or an existing one."""

from __future__ import annotations

from contextlib import contextmanager

__all__ = ["NO_WORKER_TIMEOUT_S", "MAX_WORKERS_PER_CPU", "SchedulerError",
           "add_cluster_arguments", "check_workers", "dask_client", "max_local_workers",
           "probe_scheduler", "results_as_completed"]


#: seconds a run waits with no live worker before it fails (``--no-worker-timeout-s``)
NO_WORKER_TIMEOUT_S = 120.0
#: seconds to wait for a --scheduler to answer before giving up
SCHEDULER_CONNECT_TIMEOUT_S = 20.0


#: local worker processes per CPU at most: each is a Python process with its own catalogue
#: and tables (~0.3 GB), so more than a few per core only adds memory and start-up time
MAX_WORKERS_PER_CPU = 4


def max_local_workers() -> int:
    """The most local workers ``--workers`` may ask for.

    Each worker is a Python process holding its own catalogue and tables (~0.3 GB), so more
    than :data:`MAX_WORKERS_PER_CPU` per CPU only adds memory and start-up time.

    Returns
    -------
    int
        :data:`MAX_WORKERS_PER_CPU` times the CPUs this process may run on (its affinity mask
        where the platform has one, else ``os.cpu_count()``).
    """
    import os

    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return MAX_WORKERS_PER_CPU * max(1, cpus)


def check_workers(workers) -> int:
    """Check a ``--workers`` value: a whole number within 1 .. :func:`max_local_workers`.

    Parameters
    ----------
    workers : int
        Local Dask worker processes asked for (a bool is refused).

    Returns
    -------
    int
        ``workers``, unchanged.

    Raises
    ------
    ValueError
        Not a whole number >= 1, or more than this machine allows; the message names
        ``--workers``, the rule and the value.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        msg = (f"--workers must be a whole number >= 1 (local Dask worker processes), "
               f"got {workers!r}")
        raise ValueError(msg)
    top = max_local_workers()
    if workers > top:
        msg = (f"--workers must be <= {top} local Dask worker processes ({MAX_WORKERS_PER_CPU} "
               f"per CPU of this machine; use --scheduler for a larger cluster), got {workers}")
        raise ValueError(msg)
    return workers


class SchedulerError(RuntimeError):
    """The Dask scheduler cannot be reached, or has had no live worker for too long."""


@contextmanager
def dask_client(*, workers: int | None = None, scheduler: str | None = None,
                connect_timeout_s: float | None = None):
    """A ``dask.distributed.Client`` for the duration of a ``with`` block.

    On ``scheduler`` when given; otherwise on a local cluster of ``workers`` single-threaded
    processes bound to 127.0.0.1, its dashboard on a free port (so parallel runs do not fight
    over 8787). The client, and a local cluster, are closed on leaving.

    Parameters
    ----------
    workers : int, optional
        Local worker processes (checked by :func:`check_workers`); used without
        ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler, ``tcp://HOST:PORT``.
    connect_timeout_s : float, optional
        How long to wait for ``scheduler`` to answer, s (default
        ``SCHEDULER_CONNECT_TIMEOUT_S``, 20 s).

    Yields
    ------
    dask.distributed.Client
        The connected client.

    Raises
    ------
    SchedulerError
        ``scheduler`` did not answer within ``connect_timeout_s``.
    """
    from dask.distributed import Client, LocalCluster

    cluster = None
    if connect_timeout_s is None:
        connect_timeout_s = SCHEDULER_CONNECT_TIMEOUT_S
    if scheduler:
        try:
            client = Client(scheduler, timeout=connect_timeout_s)
        except OSError as exc:  # TimeoutError included
            msg = (f"--scheduler {scheduler}: no Dask scheduler answered within "
                   f"{connect_timeout_s:g} s ({exc})")
            raise SchedulerError(msg) from None
    else:
        check_workers(workers)
        # the scheduler's HTTP server on a free loopback port: with None it takes 8787 and
        # warns when another cluster (another run, a parallel test) holds it
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address="127.0.0.1:0")
        client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def probe_scheduler(scheduler: str, *, timeout_s: float | None = None) -> None:
    """Fail now, before an output folder is made, when ``scheduler`` does not answer.

    Parameters
    ----------
    scheduler : str
        Dask scheduler address, ``tcp://HOST:PORT``.
    timeout_s : float, optional
        How long to wait for it, s (default ``SCHEDULER_CONNECT_TIMEOUT_S``, 20 s).

    Raises
    ------
    SchedulerError
        No scheduler answered in time.
    """
    timeout_s = SCHEDULER_CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
    with dask_client(scheduler=scheduler, connect_timeout_s=timeout_s):
        pass


def results_as_completed(client, futures, *, where: str,
                         no_worker_timeout_s: float = NO_WORKER_TIMEOUT_S,
                         poll_s: float = 0.25):
    """Yield each task's result as it finishes, failing when the cluster has no live worker.

    A cluster whose every worker died would otherwise wait forever; a worker lost mid-task is
    survived by the tasks' own ``retries``. The tasks not finished when it fails stay undone,
    and a rerun into the same output folder resumes them.

    Parameters
    ----------
    client : dask.distributed.Client
        The client the futures were submitted on (asked for its live workers).
    futures : iterable of dask.distributed.Future
        The submitted tasks.
    where : str
        What runs (``eval run``, ``dataset generate``), named in the error message.
    no_worker_timeout_s : float
        How long the cluster may have no live worker before the run fails, s.
    poll_s : float
        Sleep between checks while nothing has finished, s.

    Yields
    ------
    tuple
        ``(future, result)`` in the order the tasks finish.

    Raises
    ------
    SchedulerError
        No live worker for ``no_worker_timeout_s``.
    """
    import time

    from dask.distributed import as_completed

    pending = as_completed(futures)
    alive_at = time.monotonic()
    while not pending.is_empty():
        batch = pending.next_batch(block=False)
        if batch:
            for fut in batch:
                yield fut, fut.result()
            continue
        now = time.monotonic()
        if client.nthreads():
            alive_at = now
        elif now - alive_at > no_worker_timeout_s:
            msg = (f"{where}: no live Dask worker for {no_worker_timeout_s:g} s "
                   f"(--no-worker-timeout-s); the tasks not done yet stay undone and a rerun "
                   f"into the same --out resumes them")
            raise SchedulerError(msg)
        time.sleep(poll_s)


def add_cluster_arguments(parser) -> None:
    """Add the options of a command that runs on a Dask cluster: ``--workers N`` or
    ``--scheduler ADDRESS`` (one of them), ``--no-worker-timeout-s`` and ``--rerun MODE``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    """
    from starbench.eval.cli._argtypes import count, finite
    from starbench.eval.viz._rerun_mode import add_rerun_argument

    g = parser.add_mutually_exclusive_group()
    g.add_argument("--workers", type=count("--workers", maximum=None),
                   help="local Dask cluster with N >= 1 worker processes")
    g.add_argument("--scheduler", help="existing Dask scheduler, tcp://HOST:PORT")
    parser.add_argument("--no-worker-timeout-s", type=finite("--no-worker-timeout-s", gt=0),
                        default=NO_WORKER_TIMEOUT_S,
                        help="fail when the Dask cluster has had no live worker for this "
                             f"long (default {NO_WORKER_TIMEOUT_S:g} s)")
    add_rerun_argument(parser)
