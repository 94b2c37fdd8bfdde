"""defectfix.executors: the one seam batch and the service worker run jobs through.

Oracles: the plain Python results of the same functions (sum of squares, the environment a
fresh process sees) and the process ids of the workers against this process's id.
"""

import os

import numpy as np
import pytest

from defectfix.errors import DefectfixError
from defectfix.executors import (
    SAFE_START_METHODS,
    THREAD_VARIABLES,
    DaskExecutor,
    SerialExecutor,
    as_completed_bounded,
    process_pool,
    share,
    start_method,
    worker_count,
)


def _square_plus(item, offset):
    if item == 13:
        raise ValueError("unlucky")
    return item * item + offset


def _process_facts(_item, names):
    return os.getpid(), {n: os.environ.get(n) for n in names}


def _native_facts(_item, matrix, x):
    from solvers import native

    return native.threads(), native.default_threads(), native.NativeCSR(matrix).matvec(x)


def _native_threads(_item):
    from solvers import native

    return native.threads() if native.available() else None


def _results(executor, items, *args, **kwargs):
    got, errors = {}, {}
    for item, future in as_completed_bounded(executor, _square_plus, items, *args, **kwargs):
        try:
            got[item] = future.result()
        except ValueError as exc:
            errors[item] = str(exc)
    return got, errors


def test_start_method_never_forks():
    assert start_method() in SAFE_START_METHODS
    assert start_method("spawn") == "spawn"
    with pytest.raises(ValueError, match="not safe"):
        start_method("fork")


def test_serial_executor_runs_in_order_and_keeps_errors_in_the_future():
    executor = SerialExecutor()
    got, errors = _results(executor, range(20), 5)
    assert got == {i: i * i + 5 for i in range(20) if i != 13}
    assert errors == {13: "unlucky"}
    assert worker_count(executor) == 1 and share(executor, [1, 2]) == [1, 2]
    executor.shutdown()
    with pytest.raises(RuntimeError, match="shutdown"):
        executor.submit(int)


def test_bounded_window_holds_at_most_window_jobs():
    submitted, in_flight = [], []

    class Recording(SerialExecutor):
        def submit(self, fn, /, *args, **kwargs):
            submitted.append(args[0])
            return super().submit(fn, *args, **kwargs)

    seen = 0
    for item, _ in as_completed_bounded(Recording(), _square_plus, iter(range(10)), 0, window=3):
        seen += 1
        in_flight.append(len(submitted) - seen)
    assert sorted(submitted) == list(range(10))
    assert max(in_flight) <= 3 - 1  # the one just yielded has left the window


def test_process_pool_uses_a_safe_start_method_and_shares_the_cores():
    names = list(THREAD_VARIABLES)
    saved = {n: os.environ.pop(n, None) for n in names}
    try:
        with process_pool(2, threads_per_worker=3) as pool:
            assert pool._mp_context.get_start_method() in SAFE_START_METHODS
            facts = [f.result() for _, f in as_completed_bounded(pool, _process_facts, range(4), names)]
            got, errors = _results(pool, range(16), 1)
    finally:
        for n, value in saved.items():
            if value is not None:
                os.environ[n] = value
    assert all(pid != os.getpid() for pid, _ in facts)
    assert all(env == {n: "3" for n in names} for _, env in facts)
    assert got == {i: i * i + 1 for i in range(16) if i != 13} and errors == {13: "unlucky"}
    assert worker_count(pool) == 2
    with pytest.raises(ValueError, match="at least one worker"):
        process_pool(0)


def test_pool_workers_keep_their_openmp_threads_after_the_parent_used_them():
    """A worker forked after the parent ran OpenMP threads would be held to one thread (GNU
    OpenMP is not fork-safe); started safely it gets its share and the same products."""
    import scipy.sparse as sp

    native = pytest.importorskip("solvers.native")
    if not native.available():
        pytest.skip(native.unavailable_reason())
    matrix = sp.random_array((4000, 3000), density=0.01, rng=0, format="csr", dtype=np.float32)
    x = np.random.default_rng(1).random((3000, 3)).astype(np.float32)
    parent = native.NativeCSR(matrix).matvec(x)  # the parent's OpenMP pool has run
    for share in (None, 1):
        with process_pool(2, threads_per_worker=share) as pool:
            facts = [f.result() for _, f in as_completed_bounded(pool, _native_facts, range(2), matrix, x)]
        for threads, default, product in facts:
            assert threads == default == (share or default)
            assert np.array_equal(product, parent)  # bit-identical for any thread count


def test_a_refused_submission_is_a_failed_job():
    pool = process_pool(1)
    pool.shutdown()
    (item, future), = list(as_completed_bounded(pool, _square_plus, [2], 0))
    assert item == 2 and isinstance(future.exception(), RuntimeError)


@pytest.mark.timeout(180)
def test_dask_local_cluster_runs_the_same_jobs():
    pytest.importorskip("distributed")
    environment = dict(os.environ)
    executor = DaskExecutor(workers=2, wait_for_workers=60)
    try:
        assert dict(os.environ) == environment  # the nannies' pre-spawn settings do not leak here
        assert worker_count(executor) == 2
        offset = share(executor, 7)
        got, errors = _results(executor, range(16), offset)
        facts = [f.result() for _, f in as_completed_bounded(executor, _process_facts, range(2),
                                                            ["SOLVERS_NATIVE_THREADS"])]
        threads = [f.result() for _, f in as_completed_bounded(executor, _native_threads, range(2))]
    finally:
        executor.shutdown()
    assert got == {i: i * i + 7 for i in range(16) if i != 13} and errors == {13: "unlucky"}
    assert all(pid != os.getpid() for pid, _ in facts)
    # each of the 2 workers runs the native kernels on its share of the cores
    cores_share = os.environ.get("SOLVERS_NATIVE_THREADS") or str(max(1, (os.cpu_count() or 1) // 2))
    assert all(env["SOLVERS_NATIVE_THREADS"] == cores_share for _, env in facts)
    assert all(t is None or t == int(cores_share) for t in threads)


def test_dask_unreachable_scheduler_is_a_clear_error():
    pytest.importorskip("distributed")
    with pytest.raises(DefectfixError, match="cannot reach the Dask scheduler"):
        DaskExecutor("tcp://127.0.0.1:1", timeout=2)
