"""The job worker: claims queued corrections from the database and runs them off the request path.

One :class:`Worker` thread per server claims jobs (with a lease it renews while they run),
hands them to an executor and records each result with its pass/fail decision. Jobs survive a
restart: a queued job waits in the database, and a job whose server died keeps its expired
lease until any worker claims it again (the attempt is counted; after
``Settings.job_max_attempts`` the job fails instead).

The executor is the seam between the worker and where jobs run: anything with the
``concurrent.futures.Executor`` interface. :func:`make_executor` builds, through
:mod:`defectfix.executors` (the seam the batch shares), a local process pool (default) or, with
``worker_backend='dask'``, a Dask executor on ``dask_address`` (or a local cluster); both run
:func:`defectfix.service.correction.run_correction`.
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import socket
import threading
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from concurrent.futures.process import BrokenProcessPool

from ..errors import DefectfixError
from ..executors import DaskExecutor, process_pool
from . import crud
from .artifacts import ArtifactStore
from .core.config import Settings
from .core.db import Database
from .policy import PassFailPolicy

__all__ = ["Worker", "make_executor", "queue_correction"]

log = logging.getLogger(__name__)


def _die_with_parent() -> None:
    """On Linux, have this process killed when the server that started it dies."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):  # not Linux: a crashed server's pool exits when its task ends
        return
    if os.getppid() == 1:  # the parent died before prctl took effect
        os._exit(1)


def _warm_up() -> None:
    """Pool process initializer: die with the server, and import the pipeline before the first job."""
    _die_with_parent()
    importlib.import_module(f"{__package__}.correction")  # numpy, scipy, scikit-image: seconds when cold


def make_executor(settings: Settings) -> Executor:
    """The executor of ``settings.worker_backend``: a process pool or a Dask client's executor.

    The local pool starts its processes at once (spawned, not forked: the server has threads),
    so the first job does not wait for them.
    """
    if settings.worker_backend == "dask":
        return DaskExecutor(settings.dask_address, workers=settings.workers)
    # spawn, not forkserver: _die_with_parent needs the server itself as the process's parent
    return process_pool(settings.workers, initializer=_warm_up, method="spawn", prestart=True)


def _end(executor) -> None:
    """Shut an executor down without waiting for running jobs (they are back in the queue)."""
    for process in list((getattr(executor, "_processes", None) or {}).values()):
        process.terminate()  # a local pool: stop the running corrections now
    executor.shutdown(wait=True, cancel_futures=True)


class Worker:
    """Claims and runs correction jobs in a background thread.

    Parameters
    ----------
    settings : Settings
    db : Database
    artifacts : ArtifactStore
    executor_factory : callable, optional
        ``() -> Executor``; default ``make_executor(settings)``.
    """

    def __init__(self, settings: Settings, db: Database, artifacts: ArtifactStore, executor_factory=None):
        self.settings = settings
        self.db = db
        self.artifacts = artifacts
        self.id = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._executor_factory = executor_factory or (lambda: make_executor(settings))
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._inflight: dict[Future, tuple[int, PassFailPolicy]] = {}

    # -- control ------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="defectfix-worker")
        self._thread.start()

    def wake(self) -> None:
        """Look for new jobs now instead of at the next poll."""
        self._wake.set()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop claiming, put running jobs back in the queue, end the executor."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- loop ---------------------------------------------------------------------------------

    def _run(self) -> None:
        settings = self.settings
        executor = self._executor_factory()
        renew_every = settings.job_lease_s / 3
        tick = min(settings.job_poll_s, renew_every)
        last_renew = time.monotonic()
        try:
            while not self._stop.is_set():
                try:
                    executor = self._claim(executor)
                    if time.monotonic() - last_renew >= renew_every:
                        crud.renew_leases(self.db, worker_id=self.id, job_ids=self._job_ids(),
                                          lease_s=settings.job_lease_s)
                        last_renew = time.monotonic()
                    if self._inflight:
                        done, _ = wait(list(self._inflight), timeout=tick, return_when=FIRST_COMPLETED)
                        for future in done:
                            executor = self._record(future, executor)
                    else:
                        self._wake.wait(tick)
                        self._wake.clear()
                except Exception:  # the database may be briefly unreachable: log, wait, go on
                    log.exception("worker loop error; retrying")
                    self._stop.wait(settings.job_poll_s)
        finally:
            try:
                crud.release_jobs(self.db, worker_id=self.id, job_ids=self._job_ids(), refund=True)
            except Exception:
                log.exception("could not release running jobs; their leases will run out")
            _end(executor)

    def _job_ids(self) -> list[int]:
        return [job_id for job_id, _ in self._inflight.values()]

    def _claim(self, executor):
        free = self.settings.workers - len(self._inflight)
        if free <= 0:
            return executor
        claimed, given_up = crud.claim_jobs(self.db, worker_id=self.id, limit=free,
                                            lease_s=self.settings.job_lease_s,
                                            max_attempts=self.settings.job_max_attempts)
        for job in given_up:
            self.artifacts.clean_staging(job.id)
            log.warning("job %d failed: %s", job.id, job.error)
        if claimed:
            from .correction import run_correction  # the pipeline: imported where jobs are handed out
        for job, panel in claimed:
            self.artifacts.clean_staging(job.id)
            spec = {**job.spec, "defect_map": panel.defect_map,
                    "artifacts_dir": str(self.artifacts.root.resolve()),
                    "cache_dir": str(self.settings.cache_dir) if self.settings.cache_dir else None}
            try:
                future = executor.submit(run_correction, job.id, spec)
            except BrokenProcessPool:
                executor = self._replace(executor, [job.id])
                continue
            self._inflight[future] = (job.id, PassFailPolicy(**job.policy.rule))
            log.info("job %d (panel %d, attempt %d) started", job.id, panel.id, job.attempts)
        return executor

    def _replace(self, executor, job_ids):
        """A pool process died (killed, out of memory): requeue its jobs, start a new pool."""
        log.error("executor broke; requeueing jobs %s", job_ids)
        crud.release_jobs(self.db, worker_id=self.id, job_ids=job_ids, refund=False)
        _end(executor)
        return self._executor_factory()

    def _record(self, future: Future, executor):
        job_id, policy = self._inflight.pop(future)
        try:
            result = future.result()
        except BrokenProcessPool:
            lost = [job_id, *self._job_ids()]
            self._inflight.clear()
            return self._replace(executor, lost)
        except (DefectfixError, ValueError) as exc:
            crud.fail_job(self.db, job_id=job_id, worker_id=self.id, error=str(exc))
            log.warning("job %d failed: %s", job_id, exc)
            return executor
        except Exception as exc:  # a bug or a resource error: keep the reason with the job
            crud.fail_job(self.db, job_id=job_id, worker_id=self.id, error=f"{type(exc).__name__}: {exc}")
            log.exception("job %d crashed", job_id)
            return executor
        decision = policy.decide(result["cases"])
        if crud.finish_job(self.db, job_id=job_id, worker_id=self.id, result=result, decision=decision):
            log.info("job %d %s (worst PSNR %s dB)", job_id, "passed" if decision.passed else "failed",
                     decision.worst_psnr_db)
        return executor


def queue_correction(state, panel_id: int):
    """Queue a correction of a panel with the configured settings: ``(job, created)``.

    The job stores its geometry and correction settings as requested, so a later change of the
    configuration does not change what a queued job computes.
    """
    def spec(panel):
        return {"geometry_name": panel.geometry,
                "geometry": state.geometries.get(panel.geometry).to_dict(),
                "correction": state.settings.correction.model_dump(mode="json")}

    job, created = crud.request_correction(state.db, panel_id, spec=spec, policy=state.policy)
    if created and state.worker is not None:
        state.worker.wake()
    return job, created
