"""Where jobs run: this process, a local process pool, or a Dask cluster, behind one seam.

Every backend is a :class:`concurrent.futures.Executor` (``submit`` returns a
``concurrent.futures.Future``, ``shutdown`` ends it), so a caller writes its job loop once:

- :class:`SerialExecutor` runs each job at once, in this process (tests, debugging);
- :func:`process_pool` is a ``ProcessPoolExecutor`` whose processes are started safely (below)
  and, optionally, get their share of the cores;
- :class:`DaskExecutor` runs on a Dask distributed cluster (a scheduler address, or a
  ``LocalCluster`` of single-threaded worker processes it starts and closes itself).

:func:`share` ships a large value (a projection matrix, view images) to every worker once and
returns what a task takes in its place; :func:`as_completed_bounded` keeps a bounded window of
jobs in flight and yields them as they finish. :mod:`defectfix.batch` and the service's job
worker (:mod:`defectfix.service.worker`) both run through this module.

Start method
------------
No worker process is ever forked from the caller: a process that has started threads (the
service's worker thread, uvicorn, an OpenMP or BLAS thread pool of a native kernel) cannot be
forked safely, because the child inherits locks held by threads that do not exist in it (GNU
OpenMP hangs at the child's first parallel region). Pools use ``forkserver`` where the platform
has it (the fork server is a fresh, single-threaded process that never runs a job) and
``spawn`` otherwise; Dask's nannies are held to ``spawn`` or ``forkserver`` likewise
(:data:`SAFE_START_METHODS`).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait

from .errors import DefectfixError

__all__ = [
    "SAFE_START_METHODS",
    "THREAD_VARIABLES",
    "SerialExecutor",
    "DaskExecutor",
    "start_method",
    "process_pool",
    "local_cluster",
    "share",
    "worker_count",
    "as_completed_bounded",
]

log = logging.getLogger(__name__)

#: Start methods that never fork the calling process (see the module notes).
SAFE_START_METHODS = ("forkserver", "spawn")
#: Thread-count variables a pool process sets to its share of the cores (OpenMP, MKL, OpenBLAS,
#: and the solvers' native kernels).
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "SOLVERS_NATIVE_THREADS")


def start_method(method: str | None = None) -> str:
    """The process start method to use: ``method`` if it is safe, else the platform's best.

    Parameters
    ----------
    method : {'forkserver', 'spawn'}, optional
        Default: ``'forkserver'`` where available, else ``'spawn'``.

    Raises
    ------
    ValueError
        For ``'fork'`` or a method this platform lacks.
    """
    available = multiprocessing.get_all_start_methods()
    if method is None:
        return "forkserver" if "forkserver" in available else "spawn"
    if method not in SAFE_START_METHODS:
        raise ValueError(f"start method {method!r} is not safe for worker processes (threads and "
                         f"OpenMP do not survive fork); use one of {SAFE_START_METHODS}")
    if method not in available:
        raise ValueError(f"start method {method!r} is not available here; available: {available}")
    return method


class SerialExecutor(Executor):
    """An executor that runs every job at once, in this process, and returns its done future.

    The job's exception, if any, is stored in the future (as a pool would do), not raised by
    :meth:`submit`; ``KeyboardInterrupt`` and ``SystemExit`` are not caught.
    """

    workers = 1
    #: Jobs in flight at once for :func:`as_completed_bounded`: each runs as it is submitted.
    window = 1

    def __init__(self):
        self._shutdown = False

    def submit(self, fn, /, *args, **kwargs) -> Future:
        if self._shutdown:
            raise RuntimeError("cannot schedule new jobs after shutdown")
        future: Future = Future()
        future.set_running_or_notify_cancel()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as exc:  # handed to the caller through the future; Ctrl-C still stops
            future.set_exception(exc)
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._shutdown = True


def _initialize(threads: int | None, initializer, initargs) -> None:
    """Pool process initializer: the share of the cores, then the caller's initializer.

    The thread counts are set before the caller's initializer and every job, so libraries that
    read them when first loaded later (torch, an OpenMP runtime) see them; an existing setting
    in the environment wins. The solvers' native kernels read theirs at import, which may have
    happened already while this process unpickled its initializer: they are told directly.
    """
    if threads:
        for name in THREAD_VARIABLES:
            os.environ.setdefault(name, str(threads))
        native = sys.modules.get("solvers.native")
        if native is not None and native.available():
            native.set_threads(native.default_threads())
    if initializer is not None:
        initializer(*initargs)


def process_pool(workers: int, *, initializer: Callable | None = None, initargs: tuple = (),
                 threads_per_worker: int | None = None, method: str | None = None,
                 prestart: bool = False) -> ProcessPoolExecutor:
    """A process pool whose processes are never forked from this one.

    Parameters
    ----------
    workers : int
        Number of processes (>= 1).
    initializer, initargs :
        Run once in every process before its first job (e.g. load a projection from the cache).
    threads_per_worker : int, optional
        Sets :data:`THREAD_VARIABLES` in every process (unless already set), so that
        ``workers`` processes of multi-threaded kernels do not oversubscribe the cores.
    method : {'forkserver', 'spawn'}, optional
        Start method (:func:`start_method`).
    prestart : bool
        Start every process now instead of on the first jobs (a server that wants its first
        job not to wait for a cold process).

    Raises
    ------
    ValueError
        For ``workers < 1`` or an unsafe start method.
    """
    if isinstance(workers, bool) or int(workers) < 1:
        raise ValueError(f"a process pool needs at least one worker, got {workers!r}")
    context = multiprocessing.get_context(start_method(method))
    pool = ProcessPoolExecutor(max_workers=int(workers), mp_context=context, initializer=_initialize,
                               initargs=(threads_per_worker, initializer, tuple(initargs)))
    if prestart:
        for _ in range(int(workers)):
            pool.submit(int)  # starts a process each (started on demand otherwise)
    return pool


def local_cluster(workers: int):
    """A Dask ``LocalCluster`` of single-threaded worker processes, without two nanny side effects.

    A nanny sets ``distributed.nanny.pre-spawn-environ`` in its own process's environment (ours)
    before it spawns a worker; this process gets its environment back afterwards. And that
    setting's ``MALLOC_TRIM_THRESHOLD_`` fixes glibc's mmap threshold, so every large NumPy
    temporary is mapped and unmapped again: a prototype panel's correction took about 40 % longer
    in the workers with it (interleaved runs on the 2-core development machine), so it is left
    unset (``docker/Dockerfile`` does the same for ``dask worker`` through ``/etc/dask``). The
    nannies start their workers with a safe method (:data:`SAFE_START_METHODS`), and each worker
    runs the solvers' native kernels on its share of the cores (``SOLVERS_NATIVE_THREADS``,
    unless set here already).

    Raises
    ------
    DefectfixError
        If dask[distributed] is not installed.
    """
    try:
        import dask
        from distributed import LocalCluster
    except ImportError:
        raise DefectfixError("the Dask backend needs dask[distributed]: pip install 'defectfix[batch]'") from None

    method = dask.config.get("distributed.worker.multiprocessing-method", "spawn")
    saved = dict(os.environ)
    # each worker's share of the cores for the solvers' native kernels (Dask's own pre-spawn
    # settings hold OpenMP / MKL / OpenBLAS to 1 thread but know nothing of this one); a
    # setting in this environment wins, as in process_pool
    native_threads = os.environ.get("SOLVERS_NATIVE_THREADS") or str(max(1, (os.cpu_count() or 1) // int(workers)))
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                              "distributed.nanny.pre-spawn-environ.SOLVERS_NATIVE_THREADS": native_threads,
                              "distributed.worker.multiprocessing-method":
                                  method if method in SAFE_START_METHODS else "spawn"}):
            return LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                                dashboard_address=None, silence_logs=logging.WARNING)
    finally:
        os.environ.clear()
        os.environ.update(saved)


class DaskExecutor(Executor):
    """A Dask client's executor that owns its client (and local cluster) and closes them on shutdown.

    Parameters
    ----------
    address : str, optional
        A running scheduler, ``tcp://HOST:PORT``. Without it a :func:`local_cluster` of
        ``workers`` processes is started.
    workers : int
        Size of the local cluster (ignored with ``address``).
    timeout : float
        Seconds to reach the scheduler.
    wait_for_workers : float, optional
        Wait up to this many seconds for a first worker to join (a scheduler may have none yet).

    Attributes
    ----------
    client : distributed.Client
    workers : int
        Workers connected when the executor was made.

    Raises
    ------
    DefectfixError
        If dask[distributed] is missing, the scheduler cannot be reached, or no worker joins
        within ``wait_for_workers``.
    """

    def __init__(self, address: str | None = None, *, workers: int = 1, timeout: float = 30.0,
                 wait_for_workers: float | None = None):
        try:
            from distributed import Client
        except ImportError:
            raise DefectfixError("the Dask backend needs dask[distributed]: pip install 'defectfix[batch]'") from None

        self._cluster = None if address else local_cluster(workers)
        try:
            try:
                self.client = Client(address or self._cluster, timeout=timeout)
            except (OSError, TimeoutError) as exc:
                raise DefectfixError(f"cannot reach the Dask scheduler {address}: {exc}") from None
            if wait_for_workers is not None:
                try:
                    self.client.wait_for_workers(1, timeout=wait_for_workers)
                except TimeoutError:
                    self.client.close()
                    raise DefectfixError(f"no Dask worker joined the scheduler {self.client.scheduler.address} "
                                         f"within {wait_for_workers:g} s") from None
        except BaseException:
            if self._cluster is not None:
                self._cluster.close()
            raise
        self.workers = len(self.client.scheduler_info().get("workers", {}))
        # pure=False: every job runs, even two with equal arguments (no hashing of large inputs)
        self._executor = self.client.get_executor(pure=False)

    def submit(self, fn, /, *args, **kwargs) -> Future:
        return self._executor.submit(fn, *args, **kwargs)

    def share(self, value):
        """``value`` on every worker once; tasks given the returned future receive the value."""
        return self.client.scatter(value, broadcast=True, hash=False)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._executor.shutdown(wait=wait)
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def share(executor: Executor, value):
    """What a task submitted to ``executor`` takes in place of a large ``value`` given to every job.

    A :class:`DaskExecutor` sends it to each worker once (``scatter(broadcast=True)``); other
    executors take the value itself (in this process it is not copied; a process pool pickles
    it with every job, so give a pool large values through its initializer instead).
    """
    shared = getattr(executor, "share", None)
    return shared(value) if callable(shared) else value


def worker_count(executor: Executor) -> int:
    """How many jobs ``executor`` runs at once (1 for an unknown executor)."""
    count = getattr(executor, "workers", None) or getattr(executor, "_max_workers", None)
    return int(count or 1)


def as_completed_bounded(executor: Executor, fn: Callable, items: Iterable, *args,
                         window: int | None = None) -> Iterator[tuple[object, Future]]:
    """Run ``fn(item, *args)`` for every item, at most ``window`` in flight; yield them as they end.

    Parameters
    ----------
    executor : Executor
    fn : callable
        Must be importable by the workers (a module-level function) for a pool or Dask.
    items : iterable
        Consumed lazily: only the jobs in flight are held (and, for Dask, by the scheduler).
    *args
        Passed to every call after the item (e.g. a value from :func:`share`).
    window : int, optional
        Default: the executor's ``window`` attribute if it has one, else four jobs per worker
        and at least eight.

    Yields
    ------
    (item, Future)
        In completion order; ``future.result()`` raises the job's exception. A job the executor
        refused (e.g. a broken process pool) is yielded with that exception in its future.
    """
    window = window or getattr(executor, "window", None) or max(8, 4 * worker_count(executor))
    waiting, running = iter(items), {}

    def submit_next() -> bool:
        for item in waiting:
            try:
                running[executor.submit(fn, item, *args)] = item
            except Exception as exc:  # the executor broke: the job fails, the caller goes on
                failed: Future = Future()
                failed.set_exception(exc)
                running[failed] = item
            return True
        return False

    while len(running) < window and submit_next():
        pass
    while running:
        done, _ = wait(list(running), return_when=FIRST_COMPLETED)
        for future in done:
            item = running.pop(future)
            yield item, future
            submit_next()
