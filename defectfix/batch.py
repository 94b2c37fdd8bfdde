"""Batch correction of a lot of panels: discovery, resume, backends, summary and report.

A batch is a set of defect maps (one per panel; JSON, CSV or PNG) times a set of view images
(one image, or several bundled test images). Every (panel, view) pair is one *job*: the panel's
defects are corrected for that view with :func:`defectfix.pipeline.correct_panel` and written
with :func:`defectfix.report.write_correction` under ``OUT/panels/<panel>/<view>/``.

Resume
------
Each finished job directory holds ``done.json``: the job's key (SHA-256 of the map's bytes, the
view's pixels, the geometry and the solver settings) and the SHA-256 of every file written. A
rerun skips a job whose ``done.json`` has the same key and whose files still hash to the
recorded values, and redoes any other one. A job is written into a hidden temporary directory
and renamed into place only when complete, so a batch killed half way leaves no half-written
job that looks finished.

Backends
--------
``'serial'`` runs in this process. ``'local'`` (the default) is a process pool sized to the
cores: P is built (or loaded) once here, which stores it in the projection cache, and every
worker loads it once from that cache in its initializer. ``'dask'`` runs on a Dask
distributed cluster (``scheduler='tcp://HOST:PORT'``, or ``dask_local=N`` for a
``LocalCluster`` of N single-threaded worker processes): P, the views and the settings are
scattered to every worker once (``broadcast=True``), never shipped per task. Every job's inputs
(map bytes, view pixels, P) are the same whichever backend runs it, and so are its outputs, bit
for bit (``tests/test_batch.py`` checks it); only the entries of ``metrics.json`` listed in
:data:`VOLATILE_METRICS` (wall-clock times, whether P came from the cache) vary from run to run.
With a remote cluster the workers write the outputs themselves, so ``out_dir`` must be a path
every worker sees (a shared volume).

Yield
-----
:class:`YieldRule`: a panel passes when, for every view, the retinal PSNR against the
defect-free panel (over the lit region, :func:`defectfix.pipeline.lit_region`) is at least
``min_psnr_db`` (40 dB by default). "Before" applies it to the uncorrected (defective) panel,
"after" to the corrected one. Panels whose map could not be read or corrected are reported as
errors and left out of both yields.
"""

from __future__ import annotations

import csv
import dataclasses
import glob
import hashlib
import html
import io
import json
import logging
import math
import multiprocessing
import os
import re
import shutil
import socket
import time
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DefectfixError
from .optics import DisplayGeometry

__all__ = [
    "BACKENDS",
    "MAP_SUFFIXES",
    "VOLATILE_METRICS",
    "YieldRule",
    "BatchSettings",
    "MapSource",
    "Job",
    "BatchSummary",
    "discover_maps",
    "load_views",
    "plan_jobs",
    "run_batch",
    "stable_metrics",
]

log = logging.getLogger(__name__)

BACKENDS = ("serial", "local", "dask")
MAP_SUFFIXES = (".json", ".csv", ".png")
VOLATILE_METRICS = (("solver", "seconds"), ("solver", "operator_setup_seconds"), ("projection", "build_seconds"),
                    ("projection", "from_cache"))
"""Entries of ``metrics.json`` that differ between runs: wall-clock times, and whether this
run's P came from the cache (every job of one run reports the parent's P)."""

_FORMAT = "defectfix-batch-v1"
_DONE = "done.json"
_TMP_MARK = ".tmp-"
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


# --------------------------------------------------------------------------------------------
# Settings, yield rule, jobs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class YieldRule:
    """Pass/fail rule of one panel: retinal PSNR vs the defect-free panel >= ``min_psnr_db``.

    Parameters
    ----------
    min_psnr_db : float
        Threshold in dB on the PSNR of the retinal image against what a defect-free panel shows
        the eye (``metrics['against_panel']``, over the lit region). A PSNR of ``inf``
        (identical images, stored as ``null`` in JSON) passes.

    Notes
    -----
    A panel shown with several views passes only if every view passes.
    """

    min_psnr_db: float = 40.0

    def __post_init__(self):
        if not math.isfinite(self.min_psnr_db):
            raise DefectfixError(f"the yield threshold must be a finite PSNR in dB, got {self.min_psnr_db}")

    def passes(self, psnr_db) -> bool:
        """Whether a PSNR (None = identical images) meets the rule."""
        return psnr_db is None or psnr_db >= self.min_psnr_db

    def describe(self) -> str:
        return f"retinal PSNR vs the defect-free panel >= {self.min_psnr_db:g} dB for every view"


@dataclass(frozen=True)
class BatchSettings:
    """What every job of a batch shares: geometry and solver settings (see ``correct_panel``)."""

    geometry: DisplayGeometry = field(default_factory=DisplayGeometry.prototype)
    solver: str = "sart"
    iterations: int = 30
    tol: float = 1e-5
    target: str = "panel"
    projection_options: dict = field(default_factory=dict)
    pupils: str = "center"

    def key_text(self) -> str:
        """Stable text of every setting that changes a job's outputs."""
        return repr((self.geometry.key(), self.solver, int(self.iterations), float(self.tol),
                     self.target, sorted(self.projection_options.items()), self.pupils))

    def build_projection(self, cache_dir):
        """P for :attr:`pupils` ('center', 'grid:NxN' for the eye-box-robust correction, or
        offsets 'x,y;x,y' in mm): one pupil's, or stacked over several."""
        from .eyebox import parse_pupils
        from .projection import build_eyebox_projection, build_projection

        offsets = parse_pupils(self.pupils, self.geometry)
        if len(offsets) == 1:
            return build_projection(self.geometry, pupil_offset_mm=tuple(offsets[0]), cache_dir=cache_dir,
                                    **self.projection_options)
        return build_eyebox_projection(self.geometry, pupils=offsets, cache_dir=cache_dir,
                                       **self.projection_options)


@dataclass(frozen=True)
class MapSource:
    """A defect map file and the panel name it gets in the outputs."""

    panel: str
    path: Path


@dataclass(frozen=True)
class Job:
    """One (panel, view) correction: the map's bytes travel with the job, not its path."""

    panel: str
    view: str
    map_path: str
    map_format: str
    map_bytes: bytes = field(repr=False)
    key: str

    @property
    def relative_dir(self) -> str:
        return f"panels/{self.panel}/{self.view}"


def _safe_name(text: str) -> str:
    return _SAFE.sub("_", text).strip("._") or "x"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _view_sha256(view: np.ndarray) -> str:
    view = np.ascontiguousarray(view, dtype=np.float32)
    return _sha256(repr(view.shape).encode() + view.tobytes())


# --------------------------------------------------------------------------------------------
# Discovery
# --------------------------------------------------------------------------------------------


def _is_map_file(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in MAP_SUFFIXES


def _unique_panel_names(paths: list[Path]) -> list[str]:
    """The stem where it is unique, else stem + suffix, else parent folders too."""
    def candidates(path: Path):
        stem, ext = _safe_name(path.stem), _safe_name(path.suffix.lstrip("."))
        yield stem
        yield f"{stem}_{ext}"
        parents = [_safe_name(p) for p in path.parent.parts if p not in ("/", "")]
        for depth in range(1, len(parents) + 1):
            yield "__".join(parents[-depth:] + [f"{stem}_{ext}"])

    names = [None] * len(paths)
    options = [list(candidates(p)) for p in paths]
    for level in range(max(len(o) for o in options)):
        chosen = [o[min(level, len(o) - 1)] for o in options]
        for i, name in enumerate(chosen):
            if names[i] is None and chosen.count(name) == 1 and name not in names:
                names[i] = name
    for i, name in enumerate(names):  # identical names all the way up: number them
        if name is None:
            names[i] = f"{options[i][-1]}_{i}"
    return names


def discover_maps(inputs) -> list[MapSource]:
    """Defect maps named by directories, glob patterns or files, sorted and without repeats.

    Parameters
    ----------
    inputs : str or path, or a sequence of them
        A directory (its ``.json``, ``.csv`` and ``.png`` files, not recursive), a glob pattern
        (``**`` recurses; only those suffixes are kept) or a file (taken as it is, so a file of
        another type is reported as a bad map).

    Returns
    -------
    list of MapSource
        Panel names are the file stems, made unique (suffix, then parent folders) where two
        files share a stem.

    Raises
    ------
    DefectfixError
        If an input names nothing, or no map is found at all.
    """
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    found: dict[Path, None] = {}
    for item in inputs:
        text = str(item)
        path = Path(text)
        if path.is_dir():
            matches = sorted(p for p in path.iterdir() if _is_map_file(p))
        elif path.is_file():
            matches = [path]
        elif glob.has_magic(text):
            matches = sorted(p for p in map(Path, glob.glob(text, recursive=True)) if _is_map_file(p))
        else:
            raise DefectfixError(f"no such defect map, directory or pattern: {text}")
        if not matches:
            raise DefectfixError(f"no defect maps ({', '.join(MAP_SUFFIXES)}) in {text}")
        for match in matches:
            found.setdefault(match.resolve(), None)
    paths = list(found)
    return [MapSource(name, path) for name, path in zip(_unique_panel_names(paths), paths)]


def load_views(*, image=None, test_images=None, geometry: DisplayGeometry) -> dict:
    """The batch's view images by name: one image file, or bundled test images.

    Parameters
    ----------
    image : path, optional
        A view image (read as ``defectfix correct --image`` does).
    test_images : str or sequence of str, optional
        Names from :data:`defectfix.images.TEST_IMAGES` (or ``'all'``), each cropped to the
        display's aspect as ``defectfix demo`` does.
    geometry : DisplayGeometry

    Returns
    -------
    dict of str to ndarray, shape (H_v, W_v, 3), float32

    Raises
    ------
    DefectfixError
        Unless exactly one of ``image`` and ``test_images`` is given; ImageError for an
        unreadable image or an unknown test image.
    """
    from .images import TEST_IMAGES, load_image, test_image

    if (image is None) == (test_images is None):
        raise DefectfixError("give exactly one of a view image and a test-image set")
    if image is not None:
        return {_safe_name(Path(image).stem): load_image(image)}
    if isinstance(test_images, str):
        test_images = TEST_IMAGES if test_images == "all" else [n.strip() for n in test_images.split(",") if n.strip()]
    if not test_images:
        raise DefectfixError(f"the test-image set is empty; bundled: {', '.join(TEST_IMAGES)}")
    aspect = geometry.display_width_mm / geometry.display_height_mm
    return {name: test_image(name, aspect=aspect) for name in dict.fromkeys(test_images)}


def plan_jobs(sources, views: dict, settings: BatchSettings) -> tuple[list[Job], list[dict]]:
    """One job per (map, view); maps that cannot be read become error records instead.

    Returns
    -------
    jobs : list of Job
    errors : list of dict
        Records (see :func:`run_batch`) of the maps that could not be read.
    """
    import defectfix

    view_hashes = {name: _view_sha256(view) for name, view in views.items()}
    jobs, errors = [], []
    for source in sources:
        try:
            data = source.path.read_bytes()
        except OSError as exc:
            for view in views:
                errors.append(_error_record(source.panel, view, str(source.path),
                                            f"cannot read defect map '{source.path}': {exc.strerror or exc}"))
            continue
        map_hash = _sha256(data)
        for view in views:
            key = _sha256(repr((_FORMAT, defectfix.__version__, map_hash, view_hashes[view],
                                settings.key_text())).encode())
            jobs.append(Job(source.panel, view, str(source.path),
                            source.path.suffix.lower().lstrip("."), data, key))
    return jobs, errors


# --------------------------------------------------------------------------------------------
# One job (runs wherever the backend puts it)
# --------------------------------------------------------------------------------------------


@dataclass
class _Context:
    """What every job needs besides its own map: shipped to each worker once."""

    settings: BatchSettings
    views: dict
    out_dir: str
    projection: object = None
    init_seconds: float = 0.0
    _panels: dict = field(default_factory=dict, repr=False)

    def panel(self, view: str):
        """The view resampled into the panel image m0, once per view and process."""
        if view not in self._panels:
            from .resample import resample_view

            self._panels[view] = resample_view(self.views[view], self.settings.geometry)
        return self._panels[view]


def _error_record(panel, view, map_path, message) -> dict:
    return {"panel": panel, "view": view, "map": map_path, "status": "error", "error": message}


def _record(job: Job, metrics: dict) -> dict:
    """The deterministic summary of a finished job (from JSON-safe metrics)."""
    panel, defects, solver = metrics["against_panel"], metrics["defects"], metrics["solver"]
    return {
        "panel": job.panel,
        "view": job.view,
        "map": job.map_path,
        "status": "ok",
        "error": "",
        "iso_class": defects["iso_class"],
        "type1": defects["type1"],
        "type2": defects["type2"],
        "type3": defects["type3"],
        "psnr_defective_db": panel["defective"]["psnr_db"],
        "psnr_corrected_db": panel["corrected"]["psnr_db"],
        "ssim_defective": panel["defective"]["ssim"],
        "ssim_corrected": panel["corrected"]["ssim"],
        "psnr_corrected_vs_ideal_db": metrics["against_ideal"]["corrected"]["psnr_db"],
        "iterations": solver["iterations"],
        "kkt_residual": solver["kkt_residual"],
    }


def _commit(tmp: Path, final: Path) -> None:
    """Move a finished job directory into place (replacing an old or partial one)."""
    for attempt in range(3):
        if final.exists():
            shutil.rmtree(final, ignore_errors=True)
        try:
            os.replace(tmp, final)
            return
        except OSError:
            if attempt == 2:
                raise


def _run_job(job: Job, context: _Context) -> dict:
    """Correct one panel for one view and write its outputs; never raises for bad input."""
    import solvers

    from .defects import DefectMap
    from .pipeline import correct_panel
    from .report import json_safe, write_correction

    settings, geometry = context.settings, context.settings.geometry
    timings = {"start_unix": time.time()}
    cpu = time.process_time()
    try:
        start = time.perf_counter()
        defects = DefectMap.from_bytes(job.map_bytes, job.map_format, width=geometry.display_width_px,
                                       height=geometry.display_height_px)
        timings["read_s"] = time.perf_counter() - start
        start = time.perf_counter()
        _ = context.projection.operator  # set up once per process, reused by every later job
        timings["projection_s"] = time.perf_counter() - start
        start = time.perf_counter()
        result = correct_panel(context.views[job.view], defects, geometry, projection=context.projection,
                               panel=context.panel(job.view), solver=settings.solver, iterations=settings.iterations, tol=settings.tol,
                               target=settings.target)
        timings["correct_s"] = time.perf_counter() - start
        timings["resample_s"] = result.timings_s.get("resample", 0.0)
        timings["solve_s"] = result.timings_s.get("solve", 0.0)
    except (DefectfixError, solvers.ProblemError) as exc:
        message = str(exc)  # maps are parsed from bytes: name the file instead of '<bytes>'
        return _error_record(job.panel, job.view, job.map_path, message.replace("<bytes>", job.map_path, 1))
    except Exception as exc:  # one broken panel must not stop an overnight batch
        log.exception("job %s/%s failed", job.panel, job.view)
        return _error_record(job.panel, job.view, job.map_path, f"{type(exc).__name__}: {exc}")

    start = time.perf_counter()
    final = Path(context.out_dir) / job.relative_dir
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".{final.name}{_TMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    written = write_correction(result, tmp, title=f"{job.panel} / {job.view}")
    record = _record(job, json_safe(result.metrics))
    files = {path.name: _file_sha256(path) for path in written.values()}
    done = {"format": _FORMAT, "key": job.key, "files": files, "record": record}
    (tmp / _DONE).write_text(json.dumps(done, indent=1) + "\n")
    _commit(tmp, final)
    timings["write_s"] = time.perf_counter() - start
    timings["end_unix"] = time.time()
    timings["cpu_s"] = time.process_time() - cpu  # this process, all its threads
    return {**record, "timings": timings, "worker": f"{socket.gethostname()}:{os.getpid()}"}


def _finished_record(out_dir: Path, job: Job) -> dict | None:
    """The record of a job already done with the same key and intact files, else None."""
    folder = out_dir / job.relative_dir
    try:
        done = json.loads((folder / _DONE).read_text())
        if done.get("format") != _FORMAT or done.get("key") != job.key:
            return None
        for name, digest in done["files"].items():
            if _file_sha256(folder / name) != digest:
                return None
        return {**done["record"], "map": job.map_path}  # the same content may have moved
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _remove_partial(out_dir: Path) -> int:
    """Delete temporary job directories a killed run left behind; returns how many."""
    stale = [p for p in out_dir.glob(f"panels/*/.*{_TMP_MARK}*") if p.is_dir()]
    for path in stale:
        shutil.rmtree(path, ignore_errors=True)
    return len(stale)


def stable_metrics(metrics: dict) -> dict:
    """A copy of a ``metrics.json`` mapping without :data:`VOLATILE_METRICS` (for comparisons)."""
    out = json.loads(json.dumps(metrics))
    for section, name in VOLATILE_METRICS:
        out.get(section, {}).pop(name, None)
    return out


# --------------------------------------------------------------------------------------------
# Backends
# --------------------------------------------------------------------------------------------

_WORKER_CONTEXT: _Context | None = None
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _pool_init(context: _Context, cache_dir: str, build_seconds: float, from_cache: bool, threads: int) -> None:
    """Process-pool initializer: load P once from the cache the parent filled.

    Also gives each worker its share of the cores for libraries that read the thread count when
    first imported (torch, if the operator uses it), unless the environment already sets one.
    """
    global _WORKER_CONTEXT

    for name in _THREAD_VARIABLES:
        os.environ.setdefault(name, str(threads))

    start = time.perf_counter()
    projection = context.settings.build_projection(cache_dir)
    # the parent's bookkeeping, so metrics.json does not depend on where P came from
    context.projection = dataclasses.replace(projection, build_seconds=build_seconds, from_cache=from_cache)
    context.init_seconds = time.perf_counter() - start
    _WORKER_CONTEXT = context


def _pool_task(job: Job) -> dict:
    record = _run_job(job, _WORKER_CONTEXT)
    init = _WORKER_CONTEXT.init_seconds
    _WORKER_CONTEXT.init_seconds = 0.0  # counted once, with the worker's first job
    if "timings" in record:
        record["timings"]["projection_s"] += init
    return record


def _dask_task(job: Job, context: _Context) -> dict:
    return _run_job(job, context)


def _pool_context():
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


def _run_serial(jobs, context, on_done, info):
    info["workers"] = 1
    for job in jobs:
        on_done(job, _run_job(job, context))


def _run_local(jobs, context, on_done, info, *, workers, cache_dir):
    info["workers"] = workers
    projection, context = context.projection, dataclasses.replace(context, projection=None)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context(), initializer=_pool_init,
                               initargs=(context, str(cache_dir), projection.build_seconds,
                                         projection.from_cache, max(1, (os.cpu_count() or 1) // workers)))
    try:
        futures = {pool.submit(_pool_task, job): job for job in jobs}
        for future in as_completed(futures):
            job = futures[future]
            try:
                record = future.result()
            except Exception as exc:  # a worker died (BrokenProcessPool): report, go on
                record = _error_record(job.panel, job.view, job.map_path, f"worker failed: {exc!r}")
            on_done(job, record)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _local_cluster(cluster_class, workers: int):
    """A LocalCluster of single-threaded worker processes, without two side effects of its nannies.

    A nanny sets ``distributed.nanny.pre-spawn-environ`` in its own process's environment (ours)
    before it spawns a worker; this process gets its environment back afterwards. And that
    setting's ``MALLOC_TRIM_THRESHOLD_`` fixes glibc's mmap threshold, so every large NumPy
    temporary is mapped and unmapped again: a prototype panel's correction took about 40 % longer
    in the workers with it (interleaved runs on the 2-core development machine), so it is left
    unset (``docker/Dockerfile`` does the same for ``dask worker`` through ``/etc/dask``).
    """
    import dask

    saved = dict(os.environ)
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
            return cluster_class(n_workers=workers, threads_per_worker=1, processes=True,
                                 dashboard_address=":0", silence_logs=logging.WARNING)
    finally:
        os.environ.clear()
        os.environ.update(saved)


def _run_dask(jobs, context, on_done, info, *, scheduler, dask_local):
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_as_completed
    except ImportError:
        raise DefectfixError("the Dask backend needs dask[distributed]: pip install 'defectfix[batch]'") from None

    cluster = None
    try:
        if dask_local:
            cluster = _local_cluster(LocalCluster, dask_local)
            address = cluster
        else:
            address = scheduler
        try:
            client = Client(address, timeout="30s")
        except (OSError, TimeoutError) as exc:
            raise DefectfixError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from None
        try:
            try:
                client.wait_for_workers(1, timeout=60)
            except TimeoutError:
                raise DefectfixError(f"no Dask worker joined the scheduler {client.scheduler.address} "
                                     "within 60 s") from None
            info["workers"] = len(client.scheduler_info()["workers"])
            start = time.perf_counter()
            shared = client.scatter(context, broadcast=True, hash=False)  # P goes to each worker once
            info["ship_seconds"] = time.perf_counter() - start
            # a bounded window of tasks in flight: the scheduler holds a few maps, not the whole lot
            waiting, futures = iter(jobs), {}
            completed = dask_as_completed()

            def submit_next():
                job = next(waiting, None)
                if job is not None:
                    future = client.submit(_dask_task, job, shared, pure=False)
                    futures[future] = job
                    completed.add(future)

            for _ in range(max(8, 4 * info["workers"])):
                submit_next()
            for future in completed:
                job = futures.pop(future)
                try:
                    record = future.result()
                except Exception as exc:  # e.g. KilledWorker
                    record = _error_record(job.panel, job.view, job.map_path, f"worker failed: {exc!r}")
                on_done(job, record)
                future.release()
                submit_next()
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


# --------------------------------------------------------------------------------------------
# Summary
# --------------------------------------------------------------------------------------------


@dataclass
class BatchSummary:
    """What :func:`run_batch` did.

    Attributes
    ----------
    records : list of dict
        One per job, sorted by (panel, view): the deterministic columns of ``summary.csv``
        (``status`` 'ok' or 'error' with ``error``) plus ``pass_before`` / ``pass_after``.
    panels : list of dict
        One per panel: worst PSNR over its views before and after, pass flags, status.
    yield_before, yield_after : float or None
        Share of the measured panels that pass :class:`YieldRule` (None with no panel measured).
    counts : dict
        'jobs', 'ran', 'resumed', 'errors', 'panels', 'measured_panels', 'removed_partial'.
    timings : dict
        Wall-clock seconds: 'projection_build_s' (P built or loaded here), 'ship_s' (the Dask
        scatter), 'wall_s' (the whole call).
    job_timings : dict
        By 'panel/view', for the jobs this call ran: 'read_s', 'projection_s' (the worker's
        P load and operator set-up, non-zero for its first job only), 'correct_s' (of which
        'resample_s' and 'solve_s'), 'write_s', 'start_unix', 'end_unix', 'cpu_s' (CPU time of
        the worker process over the job) and 'worker'.
    rule : YieldRule
    backend : str
    workers : int or None
        Processes that ran jobs (None when none ran, e.g. everything was resumed).
    paths : dict
        Files written, by role.
    """

    records: list
    panels: list
    yield_before: float | None
    yield_after: float | None
    counts: dict
    timings: dict
    job_timings: dict
    rule: YieldRule
    backend: str
    workers: int | None
    paths: dict = field(default_factory=dict)


_CSV_COLUMNS = ("panel", "view", "map", "status", "iso_class", "type1", "type2", "type3",
                "psnr_defective_db", "psnr_corrected_db", "psnr_gain_db", "ssim_defective",
                "ssim_corrected", "psnr_corrected_vs_ideal_db", "iterations", "kkt_residual",
                "pass_before", "pass_after", "error")


def _psnr_value(value) -> float:
    return math.inf if value is None else float(value)


def _fmt(value, digits=3) -> str:
    if value is None or value == "":
        return ""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "inf" if math.isinf(value) else f"{value:.{digits}f}"
    return str(value)


def _summarise_panels(records, rule: YieldRule) -> list[dict]:
    panels: dict[str, list] = {}
    for record in records:
        panels.setdefault(record["panel"], []).append(record)
    out = []
    for name, rows in panels.items():
        ok = [r for r in rows if r["status"] == "ok"]
        entry = {"panel": name, "map": rows[0]["map"], "views": len(rows),
                 "status": "ok" if len(ok) == len(rows) else "error"}
        if entry["status"] == "ok":
            entry["psnr_defective_db"] = min(_psnr_value(r["psnr_defective_db"]) for r in ok)
            entry["psnr_corrected_db"] = min(_psnr_value(r["psnr_corrected_db"]) for r in ok)
            entry["iso_class"] = ok[0]["iso_class"]
            entry["pass_before"] = all(r["pass_before"] for r in ok)
            entry["pass_after"] = all(r["pass_after"] for r in ok)
        else:
            entry["error"] = "; ".join(sorted({r["error"] for r in rows if r["status"] != "ok"}))
        out.append(entry)
    return out


def _share(flags) -> float | None:
    flags = list(flags)
    return sum(flags) / len(flags) if flags else None


def _atomic_write(path: Path, data) -> None:
    tmp = path.with_name(f".{path.name}{_TMP_MARK}{os.getpid()}")
    tmp.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
    os.replace(tmp, path)


def _csv_text(records) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(_CSV_COLUMNS)
    for record in records:
        row = dict(record)
        if record["status"] == "ok":
            before, after = record["psnr_defective_db"], record["psnr_corrected_db"]
            row["psnr_gain_db"] = None if before is None or after is None else after - before
            for key in ("psnr_defective_db", "psnr_corrected_db", "psnr_corrected_vs_ideal_db"):
                row[key] = _psnr_value(record[key])
        writer.writerow([_fmt(row.get(c), 6 if c.startswith(("ssim", "kkt")) else 3) for c in _CSV_COLUMNS])
    return buffer.getvalue()


def _worst(records, count: int) -> list[dict]:
    """The ``count`` panels with the lowest corrected PSNR, each by its worst view's record."""
    def order(r):
        return (_psnr_value(r["psnr_corrected_db"]), r["panel"], r["view"])

    worst_view = {}
    for record in sorted((r for r in records if r["status"] == "ok"), key=order):
        worst_view.setdefault(record["panel"], record)
    return sorted(worst_view.values(), key=order)[:count]


def _percent(share) -> str:
    return "-" if share is None else f"{100 * share:.1f} %"


def _psnr_stats(records, key) -> dict:
    values = np.array([_psnr_value(r[key]) for r in records if r["status"] == "ok"])
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"min": None, "median": None, "mean": None, "identical": int(values.size)}
    return {"min": float(finite.min()), "median": float(np.median(finite)), "mean": float(finite.mean()),
            "identical": int(values.size - finite.size)}


def _histogram_png(records, rule: YieldRule, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    ok = [r for r in records if r["status"] == "ok"]
    before = np.array([_psnr_value(r["psnr_defective_db"]) for r in ok])
    after = np.array([_psnr_value(r["psnr_corrected_db"]) for r in ok])
    finite = np.concatenate([before[np.isfinite(before)], after[np.isfinite(after)], [rule.min_psnr_db]])
    bins = np.linspace(np.floor(finite.min()) - 1, np.ceil(finite.max()) + 1, 31)
    fig, ax = plt.subplots(figsize=(7, 3.6), constrained_layout=True)
    ax.hist(before[np.isfinite(before)], bins=bins, alpha=0.6, label="uncorrected")
    ax.hist(after[np.isfinite(after)], bins=bins, alpha=0.6, label="corrected")
    ax.axvline(rule.min_psnr_db, color="k", linestyle="--", label=f"pass >= {rule.min_psnr_db:g} dB")
    ax.set_xlabel("retinal PSNR vs defect-free panel (dB)")
    ax.set_ylabel("jobs (panel x view)")
    ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    identical = int((~np.isfinite(before)).sum())
    ax.set_title(f"PSNR distribution, {len(ok)} jobs" + (f" ({identical} defect-free, not shown)" if identical else ""))
    ax.legend()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _markdown(summary: BatchSummary, worst) -> str:
    c = summary.counts
    before, after = (_psnr_stats(summary.records, k) for k in ("psnr_defective_db", "psnr_corrected_db"))
    lines = [
        "# defectfix batch summary",
        "",
        f"{c['panels']} panels x {len({r['view'] for r in summary.records})} view(s) = {c['jobs']} jobs; "
        f"{c['errors']} jobs failed. Pass rule: {summary.rule.describe()}.",
        "",
        "| | uncorrected | corrected |",
        "|---|---:|---:|",
        f"| yield ({c['measured_panels']} panels measured) | {_percent(summary.yield_before)} | "
        f"{_percent(summary.yield_after)} |",
    ]
    for stat in ("min", "median", "mean"):
        lines.append(f"| PSNR {stat} (dB) | {_fmt(before[stat], 2) or '-'} | {_fmt(after[stat], 2) or '-'} |")
    lines += ["", f"## Worst {len(worst)} panels (lowest corrected PSNR, each at its worst view)", "",
              "| panel | view | ISO class | uncorrected dB | corrected dB | retinal images |",
              "|---|---|---|---:|---:|---|"]
    for r in worst:
        before, after = (_fmt(_psnr_value(r[k]), 2) for k in ("psnr_defective_db", "psnr_corrected_db"))
        lines.append(f"| {r['panel']} | {r['view']} | {r['iso_class']} | {before} | {after} "
                     f"| panels/{r['panel']}/{r['view']}/retina.png |")
    errors = [r for r in summary.records if r["status"] != "ok"]
    if errors:
        lines += ["", f"## Failed ({len(errors)})", "", "| panel | view | map | error |", "|---|---|---|---|"]
        for r in errors:
            lines.append(f"| {r['panel']} | {r['view']} | {r['map']} | {r['error'].replace('|', '/')} |")
    lines += ["", "Every job: summary.csv. Distribution: psnr_histogram.png. Report: report.html.", ""]
    return "\n".join(lines)


def _html_figure(record) -> str:
    panel, view = html.escape(record["panel"]), html.escape(record["view"])
    before = _fmt(_psnr_value(record["psnr_defective_db"]), 2)
    after = _fmt(_psnr_value(record["psnr_corrected_db"]), 2)
    return (f'<figure><img src="panels/{panel}/{view}/retina.png" alt="retinal images of {panel}">'
            f"<figcaption>{panel} / {view}: {before} dB uncorrected, {after} dB corrected</figcaption></figure>")


def _html(summary: BatchSummary, worst) -> str:
    e = html.escape
    c = summary.counts
    rows = []
    for r in summary.records:
        if r["status"] == "ok":
            cells = [r["panel"], r["view"], r["iso_class"], _fmt(_psnr_value(r["psnr_defective_db"]), 2),
                     _fmt(_psnr_value(r["psnr_corrected_db"]), 2), _fmt(r["pass_before"]), _fmt(r["pass_after"]), ""]
        else:
            cells = [r["panel"], r["view"], "", "", "", "", "", r["error"]]
        rows.append("<tr>" + "".join(f"<td>{e(str(x))}</td>" for x in cells) + "</tr>")
    figures = "".join(_html_figure(r) for r in worst)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>defectfix batch report</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 8px;text-align:right}}figure img{{max-width:100%}}</style>
</head><body>
<h1>defectfix batch report</h1>
<p>{c['panels']} panels, {c['jobs']} jobs (panel x view), {c['errors']} jobs failed. Pass rule: {e(summary.rule.describe())}.</p>
<table><tr><th></th><th>uncorrected</th><th>corrected</th></tr>
<tr><th>yield ({c['measured_panels']} panels measured)</th><td>{_percent(summary.yield_before)}</td>
<td>{_percent(summary.yield_after)}</td></tr></table>
<h2>PSNR distribution</h2><img src="psnr_histogram.png" alt="PSNR histogram">
<h2>Worst {len(worst)} panels: retinal images (each at its worst view)</h2>{figures}
<h2>All jobs</h2>
<table><tr><th>panel</th><th>view</th><th>ISO class</th><th>uncorrected dB</th><th>corrected dB</th>
<th>pass before</th><th>pass after</th><th>error</th></tr>
{chr(10).join(rows)}
</table></body></html>
"""


def _write_reports(summary: BatchSummary, out_dir: Path, worst_count: int, manifest: dict) -> dict:
    worst = _worst(summary.records, worst_count)
    paths = {
        "summary_csv": out_dir / "summary.csv",
        "summary_md": out_dir / "summary.md",
        "report_html": out_dir / "report.html",
        "histogram_png": out_dir / "psnr_histogram.png",
        "manifest": out_dir / "manifest.json",
    }
    _atomic_write(paths["summary_csv"], _csv_text(summary.records))
    _atomic_write(paths["summary_md"], _markdown(summary, worst))
    _atomic_write(paths["report_html"], _html(summary, worst))
    if any(r["status"] == "ok" for r in summary.records):
        _histogram_png(summary.records, summary.rule, paths["histogram_png"])
    else:
        paths.pop("histogram_png")
    from .report import json_safe

    _atomic_write(paths["manifest"], json.dumps(json_safe(manifest), indent=1) + "\n")
    return paths


# --------------------------------------------------------------------------------------------
# The batch
# --------------------------------------------------------------------------------------------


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

    Returns
    -------
    BatchSummary

    Raises
    ------
    DefectfixError
        For no maps, an unknown backend, solver or target, or an unreachable scheduler. A bad
        map is not an exception: it is an error record in the summary.

    Notes
    -----
    The 'local' and 'dask_local' backends start worker processes with ``forkserver`` / ``spawn``,
    so a script that calls this must guard its entry point with ``if __name__ == "__main__":``.
    """
    import solvers

    from .pipeline import TARGETS
    from .projection import default_cache_dir

    wall = time.perf_counter()
    settings = settings or BatchSettings()
    rule = rule or YieldRule()
    if backend not in BACKENDS:
        raise DefectfixError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "dask" and not (scheduler or dask_local):
        raise DefectfixError("the Dask backend needs a scheduler address (tcp://HOST:PORT) or a LocalCluster size")
    if settings.solver not in solvers.available():
        raise DefectfixError(f"unknown solver {settings.solver!r}; available: {', '.join(solvers.available())}")
    if settings.target not in TARGETS:
        raise DefectfixError(f"target must be one of {TARGETS}, got {settings.target!r}")
    if not views:
        raise DefectfixError("a batch needs at least one view image")
    out_dir = Path(out_dir).resolve()
    cache_dir = Path(cache_dir) if cache_dir else default_cache_dir()
    is_sources = isinstance(maps, (list, tuple)) and maps and all(isinstance(m, MapSource) for m in maps)
    sources = list(maps) if is_sources else discover_maps(maps)
    views = {_safe_name(name): np.asarray(view, dtype=np.float32) for name, view in views.items()}
    jobs, records = plan_jobs(sources, views, settings)
    out_dir.mkdir(parents=True, exist_ok=True)
    removed = _remove_partial(out_dir)

    pending, resumed = [], set()
    for job in jobs:
        record = _finished_record(out_dir, job) if resume else None
        if record is None:
            pending.append(job)
        else:
            records.append(record)
            resumed.add((job.panel, job.view))
    total = len(jobs) + len(records) - len(resumed)
    if progress:
        progress(len(records), total, None)

    info = {"workers": None, "ship_seconds": 0.0}
    job_timings = {}
    build_seconds = 0.0
    if pending:
        start = time.perf_counter()
        projection = settings.build_projection(cache_dir)
        build_seconds = time.perf_counter() - start
        context = _Context(settings, views, str(out_dir), projection)

        def on_done(job, record):
            if "timings" in record:
                job_timings[f"{job.panel}/{job.view}"] = {**record.pop("timings"), "worker": record.pop("worker")}
            records.append(record)
            if record["status"] != "ok":
                log.warning("%s / %s: %s", record["panel"], record["view"], record["error"])
            if progress:
                progress(len(records), total, record)

        if backend == "serial":
            _run_serial(pending, context, on_done, info)
        elif backend == "local":
            count = max(1, min(workers or os.cpu_count() or 1, len(pending)))
            _run_local(pending, context, on_done, info, workers=count, cache_dir=cache_dir)
        else:
            _run_dask(pending, context, on_done, info, scheduler=scheduler, dask_local=dask_local)

    records.sort(key=lambda r: (r["panel"], r["view"]))
    for record in records:
        if record["status"] == "ok":
            record["pass_before"] = rule.passes(record["psnr_defective_db"])
            record["pass_after"] = rule.passes(record["psnr_corrected_db"])
    panels = _summarise_panels(records, rule)
    measured = [p for p in panels if p["status"] == "ok"]
    summary = BatchSummary(
        records=records,
        panels=panels,
        yield_before=_share(p["pass_before"] for p in measured),
        yield_after=_share(p["pass_after"] for p in measured),
        counts={"jobs": len(records), "ran": len(records) - len(resumed), "resumed": len(resumed),
                "errors": sum(r["status"] != "ok" for r in records), "panels": len(panels),
                "measured_panels": len(measured), "removed_partial": removed},
        timings={"projection_build_s": build_seconds, "ship_s": info["ship_seconds"]},
        job_timings=job_timings,
        rule=rule,
        backend=backend,
        workers=info["workers"],
    )
    summary.timings["wall_s"] = time.perf_counter() - wall
    manifest = {
        "format": _FORMAT,
        "settings": {"geometry": settings.geometry.to_dict(), "solver": settings.solver,
                     "iterations": settings.iterations, "tol": settings.tol, "target": settings.target,
                     "projection_options": settings.projection_options},
        "rule": {"min_psnr_db": rule.min_psnr_db, "description": rule.describe()},
        "backend": backend, "workers": info["workers"], "counts": summary.counts, "timings": summary.timings,
        "jobs": [{"panel": j.panel, "view": j.view, "map": j.map_path, "key": j.key,
                  "resumed": (j.panel, j.view) in resumed,
                  "timings": job_timings.get(f"{j.panel}/{j.view}")} for j in jobs],
    }
    summary.paths = _write_reports(summary, out_dir, worst, manifest)
    return summary
