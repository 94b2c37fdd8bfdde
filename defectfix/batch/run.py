"""The batch: plan, resume, run on a backend, summarise (:func:`run_batch`)."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from ..errors import DefectfixError
from .backends import BACKENDS, JobContext, draw_figure, run_jobs, save_figure
from .jobs import (
    BatchSettings,
    MapSource,
    discover_maps,
    manifest,
    plan_jobs,
    remove_partial,
    safe_name,
    split_finished,
)
from .report import BatchSummary, YieldRule, summarise, worst_records, write_reports

__all__ = ["run_batch"]

log = logging.getLogger(__name__)

#: Up to this many report figures (``worst``), the parent draws them from the retinal images the
#: jobs send back and holds those of at most ``2 * worst + 8`` jobs at a time (2.4 MB each for
#: the prototype); a larger report has its figures recomputed and drawn by the workers.
MAX_HELD_FIGURES = 32


def run_batch(
    maps,
    views: dict,
    out_dir,
    settings: BatchSettings | None = None,
    *,
    backend: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    dask_local: int | None = None,
    rule: YieldRule | None = None,
    worst: int = 6,
    resume: bool = True,
    cache_dir=None,
    progress=None,
    compiled: dict | None = None,
) -> BatchSummary:
    """Correct every (panel, view) of a batch, resuming finished jobs, and write the summary.

    Parameters
    ----------
    maps : path, glob or sequence of them, or list of MapSource
        Defect maps (see :func:`discover_maps`).
    views : dict of str to ndarray, shape (H_v, W_v, 3)
        View images by name (see :func:`load_views`).
    out_dir : path
        ``panels/<panel>/<view>/`` per job (``corrected.png`` 16-bit, ``corrected.npy``,
        ``metrics.json``, ``retina.png``, ``done.json``), then ``summary.csv``, ``summary.md``,
        ``report.html``, ``psnr_histogram.png`` and ``manifest.json`` (timings, per job).
    settings : BatchSettings, optional
        Geometry and solver; default the prototype, SART, 30 iterations, target 'panel'.
    backend : {'local', 'serial', 'dask'}
        Process pool, this process, or a Dask cluster (needs ``scheduler`` or ``dask_local``).
    workers : int, optional
        Pool size for 'local'; default the number of cores (at most the number of jobs).
    scheduler : str, optional
        Address of a running Dask scheduler, ``tcp://HOST:PORT``.
    dask_local : int, optional
        Start a ``LocalCluster`` with this many single-threaded worker processes (closed at the end).
    rule : YieldRule, optional
        Pass/fail rule (default 40 dB); it is applied when summarising, so changing it on a
        rerun needs no recomputation.
    worst : int
        How many of the worst panels' retinal images the report shows.
    resume : bool
        Skip jobs already done with the same inputs (verified by content hash). False redoes all.
    cache_dir : path, optional
        Projection cache (default :func:`defectfix.projection.default_cache_dir`).
    progress : callable(done, total, record), optional
        Called once with ``record=None`` after planning, then after every job.
    compiled : dict, optional
        Also write every panel's compiled correction (``panels/<panel>/compiled.dfc`` + ``.json``,
        ``compiled.csv``: :func:`defectfix.batch.compiled.compile_lot`) with these options of
        :func:`defectfix.compiled.compile_correction` (``{}``: the defaults); None: not.

    Returns
    -------
    BatchSummary

    Raises
    ------
    DefectfixError
        For no maps, an unknown backend or an unreachable scheduler. A bad
        map is not an exception: it is an error record in the summary.

    Notes
    -----
    The 'local' and 'dask_local' backends start worker processes with ``forkserver`` / ``spawn``,
    so a script that calls this must guard its entry point with ``if __name__ == "__main__":``.
    """
    from ..projection import default_cache_dir

    wall = time.perf_counter()
    settings = settings or BatchSettings()
    rule = rule or YieldRule()
    if backend not in BACKENDS:
        raise DefectfixError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "dask" and not (scheduler or dask_local):
        raise DefectfixError("the Dask backend needs a scheduler address (tcp://HOST:PORT) or a LocalCluster size")
    if not views:
        raise DefectfixError("a batch needs at least one view image")
    out_dir = Path(out_dir).resolve()
    cache_dir = Path(cache_dir) if cache_dir else default_cache_dir()
    is_sources = isinstance(maps, (list, tuple)) and maps and all(isinstance(m, MapSource) for m in maps)
    sources = list(maps) if is_sources else discover_maps(maps)
    views = {safe_name(name): np.asarray(view, dtype=np.float32) for name, view in views.items()}
    jobs, records = plan_jobs(sources, views, settings)
    out_dir.mkdir(parents=True, exist_ok=True)
    removed = remove_partial(out_dir)

    pending, finished = split_finished(out_dir, jobs) if resume else (jobs, [])
    records += finished
    resumed = {(r["panel"], r["view"]) for r in finished}
    total = len(records) + len(pending)
    if progress:
        progress(len(records), total, None)

    info, job_timings, build_seconds = {"workers": None, "ship_seconds": 0.0}, {}, 0.0
    # the jobs send their retinal images back, and this process keeps those of the panels that
    # may still be among the report's worst: it draws each figure once it is certain to be in
    # the report (mostly during the lot's tail); the workers draw those it lacks (resumed jobs)
    # (not for a report of very many figures: the parent would hold all their images)
    send = 0 < worst <= MAX_HELD_FIGURES and not settings.figures
    context = JobContext(settings, views, str(out_dir), send_retina=send)
    retinas = _WorstRetinas(worst if send else 0, pending)

    def draw(job, seen) -> None:
        save_figure(out_dir / job.relative_dir, seen, job, target=settings.spec.target)

    def on_done(job, record):
        if "timings" in record:
            job_timings[f"{job.panel}/{job.view}"] = {**record.pop("timings"), "worker": record.pop("worker")}
        retinas.add(job, record.pop("retina", None), records)
        records.append(record)
        retinas.draw_settled(records, draw)  # the lot's tail: figures certain to be in the report
        if record["status"] != "ok":
            log.warning("%s / %s: %s", record["panel"], record["view"], record["error"])
        if progress:
            progress(len(records), total, record)

    def after():
        figure_jobs = [job for job in _figure_jobs(records, worst, jobs) if not retinas.drawn(job)]
        here = [job for job in figure_jobs if retinas.has(job)]

        def draw_here() -> int:
            for job in here:
                draw(job, retinas.get(job))
            return len(here) + retinas.drawn_count

        return [job for job in figure_jobs if not retinas.has(job)], draw_here

    if pending:
        start = time.perf_counter()
        context.projection = settings.build_projection(cache_dir)
        build_seconds = time.perf_counter() - start
        info = run_jobs(pending, context, on_done,
                        backend=backend, workers=workers, scheduler=scheduler, dask_local=dask_local,
                        cache_dir=cache_dir, after=after)

    summary = summarise(records, rule, ran=len(records) - len(resumed), resumed=len(resumed),
                        removed_partial=removed, job_timings=job_timings, backend=backend,
                        workers=info["workers"],
                        timings={"projection_build_s": build_seconds, "ship_s": info["ship_seconds"]})
    if compiled is not None:
        from .compiled import compile_lot

        start = time.perf_counter()
        if context.projection is None:  # every job was resumed: P from the cache
            context.projection = settings.build_projection(cache_dir)
        compile_lot(sources, settings, views, out_dir, context.projection, resume=resume, options=compiled)
        summary.timings["compiled_s"] = time.perf_counter() - start
    if pending:  # drawn by the workers before they stopped
        summary.timings["report_figures"] = info["figures"]
        summary.timings["report_figures_s"] = info["figures_seconds"]
    else:  # every job was resumed: no worker started, draw here (P from the cache)
        start = time.perf_counter()
        figure_jobs = _figure_jobs(records, worst, jobs)
        if figure_jobs:
            context.projection = context.projection or settings.build_projection(cache_dir)
        summary.timings["report_figures"] = sum(draw_figure(job, context) for job in figure_jobs)
        summary.timings["report_figures_s"] = time.perf_counter() - start
    summary.timings["wall_s"] = time.perf_counter() - wall
    summary.paths = write_reports(summary, out_dir, worst, manifest(
        settings, rule, backend=backend, workers=info["workers"], counts=summary.counts,
        timings=summary.timings, jobs=jobs, resumed=resumed, job_timings=job_timings))
    if compiled is not None:
        summary.paths["compiled_csv"] = out_dir / "compiled.csv"
    return summary


def _figure_jobs(records: list, worst: int, jobs: list) -> list:
    """The jobs of the report's ``worst`` panels (:func:`worst_records`), whose retina.png the
    batch draws after the jobs where a job did not (:func:`~defectfix.batch.backends.draw_figure`)."""
    by_name = {(job.panel, job.view): job for job in jobs}
    found = (by_name.get((record["panel"], record["view"])) for record in worst_records(records, worst))
    return [job for job in found if job is not None]


class _WorstRetinas:
    """The retinal images (centre pupil's :class:`~defectfix.metrics.RetinalMetrics`) the jobs
    sent back, kept only for the jobs that may still be among the report's ``worst`` panels.

    A job that has dropped out of :func:`worst_records` of the records so far never comes back
    (later records can only push it further down, or replace it as its panel's worst view), so
    the held images are pruned to those whenever they exceed ``2 * worst + 8``: memory stays
    bounded however long the lot. The first ``add`` also starts importing matplotlib in a
    background thread (the figures' cost beyond drawing, ~0.3 s), while the workers are busy.

    Parameters
    ----------
    worst : int
    pending : list of Job
        The jobs this call runs (each ``add`` is one of them done).
    """

    def __init__(self, worst: int, pending=()):
        self.worst = worst
        self._held: dict = {}
        self._limit = 2 * worst + 8
        self._left = Counter(job.panel for job in pending)  # jobs still to come, per panel
        self._drawn: set = set()

    def add(self, job, seen, records: list) -> None:
        """``job`` is done (its record not yet in ``records``), ``seen`` its images or None."""
        self._left[job.panel] -= 1
        if seen is None or self.worst <= 0:
            return
        if not self._held:
            threading.Thread(target=_import_matplotlib, name="defectfix-matplotlib", daemon=True).start()
        self._held[(job.panel, job.view)] = (job, seen)
        if len(self._held) > self._limit:
            keep = {(r["panel"], r["view"]) for r in worst_records(records, self.worst)} | {(job.panel, job.view)}
            self._held = {key: value for key, value in self._held.items() if key in keep}

    def draw_settled(self, records: list, draw) -> None:
        """``draw(job, seen)`` now for every held job certain to be in the final report.

        With R jobs still to come, each can take at most one place among the worst, so the
        first ``worst - R`` of :func:`worst_records` stay among them, as long as no job of
        their panel is still to come (which could make another view the panel's worst). The
        lot's last jobs so draw most of the report's figures while the workers finish.
        """
        remaining = sum(self._left.values())
        if self.worst <= 0 or remaining >= self.worst:
            return
        for record in worst_records(records, self.worst - remaining):
            key = (record["panel"], record["view"])
            if key in self._held and key not in self._drawn and not self._left[record["panel"]]:
                draw(*self._held[key])
                self._drawn.add(key)

    @property
    def drawn_count(self) -> int:
        return len(self._drawn)

    def drawn(self, job) -> bool:
        return (job.panel, job.view) in self._drawn

    def has(self, job) -> bool:
        return (job.panel, job.view) in self._held

    def get(self, job):
        return self._held[(job.panel, job.view)][1]


def _import_matplotlib() -> None:
    """What the report's figures import (:func:`defectfix.report.save_retina_figure`)."""
    try:
        import matplotlib.backends.backend_agg  # noqa: F401
        import matplotlib.figure  # noqa: F401
    except Exception:  # the figure's own import says what is wrong
        pass
