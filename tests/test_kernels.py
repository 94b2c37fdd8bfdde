"""Fast operators (solvers.operators, solvers.backends, solvers.kernels), the fast P builder and eye-box stacking (defectfix.projection).

Oracles, each independent of the code under test:
- products: the straightforward scipy CSR product ``P @ X`` / ``P.T @ Y`` (what a user writes);
- SART: ``solvers.SART`` itself (the reference transcription of eq. S.5 / S.6, tested against a
  dense oracle in test_solvers_sart.py);
- P builder: `_reference_trace`, every ray traced on its own row of a COO matrix with
  duplicates summed by scipy (the builder before it was vectorised per row);
- eye box: ``scipy.sparse.vstack`` of per-pupil ``build_projection`` results.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import scipy.sparse as sp
from numpy.testing import assert_allclose, assert_array_equal

import solvers
from defectfix import projection as projection_module
from defectfix.errors import ProjectionError
from defectfix.pipeline import solver_operator
from defectfix.projection import (
    build_eyebox_projection,
    build_projection,
    eyebox_pupil_grid,
    pupil_samples_unit_disk,
)
from solvers import SART, Problem, SparseOperator, dottest
from solvers.errors import OperatorError
from solvers.kernels import (
    ColumnCompaction,
    PaddedOperator,
    SARTKernel,
    TorchCSROperator,
    compact_columns,
    compact_problem,
    fast_operator,
    padded_layout,
    torch_available,
)

needs_torch = pytest.mark.skipif(not torch_available(), reason="torch (the 'fast' extra) is not installed")


def _random_matrix(rng, m, n, *, density=0.05, empty_rows=(), empty_cols=(), duplicates=True):
    """Nonnegative COO with repeated (row, col) pairs, chosen empty rows and columns."""
    count = max(1, int(density * m * n))
    rows = rng.integers(0, m, count)
    cols = rng.integers(0, n, count)
    if duplicates:  # repeat a third of the entries: COO sums them
        rows = np.concatenate([rows, rows[: count // 3]])
        cols = np.concatenate([cols, cols[: count // 3]])
    keep = ~np.isin(rows, empty_rows) & ~np.isin(cols, empty_cols)
    values = rng.random(keep.sum()).astype(np.float32)
    return sp.coo_array((values, (rows[keep], cols[keep])), shape=(m, n))


def _assert_close_f32(actual, expected, scale):
    """Equal to float32 rounding: error below a few ulps of the magnitude that was summed."""
    assert actual.shape == expected.shape
    tol = 8 * np.finfo(np.float32).eps * np.maximum(scale, 1e-30)
    assert np.all(np.abs(np.asarray(actual, np.float64) - expected) <= tol)


CASES = [
    dict(m=50, n=80, density=0.05),
    dict(m=120, n=40, density=0.2, empty_rows=[0, 7, 119], empty_cols=[0, 3, 39]),
    dict(m=1, n=30, density=0.3),
    dict(m=64, n=64, density=0.0005),  # almost empty
]


# --------------------------------------------------------------------------------- operators


@needs_torch
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("channels", [1, 3])
def test_torch_operator_equals_scipy_product(case, channels):
    rng = np.random.default_rng(channels + case["m"])
    coo = _random_matrix(rng, **case)
    reference = sp.csr_array(coo, dtype=np.float64)  # sums the duplicates, exactly in float64
    op = TorchCSROperator(coo)
    assert op.shape == coo.shape and op.dtype == np.float32
    x = rng.standard_normal((case["n"], channels)).astype(np.float32)
    y = rng.standard_normal((case["m"], channels)).astype(np.float32)
    _assert_close_f32(op.matvec(x), reference @ x, abs(reference) @ np.abs(x))
    _assert_close_f32(op.rmatvec(y), reference.T @ y, abs(reference).T @ np.abs(y))
    assert_allclose(op.row_sums(), reference.sum(axis=1), rtol=1e-6)
    assert_allclose(op.col_sums(), reference.sum(axis=0), rtol=1e-6)
    assert dottest(op, channels=channels, rng=1)
    # 1-D in, 1-D out; float64 in, float64 out (computed in float64 on the float32 coefficients)
    assert op.matvec(x[:, 0]).shape == (case["m"],)
    x64 = x.astype(np.float64)
    out64 = op.matvec(x64)
    assert out64.dtype == np.float64
    assert_allclose(out64, sp.csr_array(coo, dtype=np.float32).astype(np.float64) @ x64, rtol=1e-12, atol=1e-12)


@needs_torch
def test_torch_operator_float64_copy_and_uncompacted_layout():
    rng = np.random.default_rng(5)
    coo = _random_matrix(rng, 40, 60, density=0.1, empty_cols=[1, 2, 3])
    op = TorchCSROperator(coo)
    op64 = op.astype(np.float64)
    assert op64.dtype == np.float64 and op.astype(np.float64) is op64 and op64.astype(np.float32) is op
    x = rng.standard_normal((60, 3))
    assert_allclose(op64.matvec(x), sp.csr_array(coo, dtype=np.float64) @ x, rtol=1e-12)
    plain = TorchCSROperator(coo, compact=False)
    assert plain.compaction.is_identity
    x32 = x.astype(np.float32)
    assert_allclose(plain.matvec(x32), op.matvec(x32), rtol=1e-6, atol=1e-6)


@needs_torch
def test_wrapping_never_changes_the_callers_matrix():
    rng = np.random.default_rng(2)
    csr = sp.csr_array(_random_matrix(rng, 20, 20, density=0.2, duplicates=False))
    csr = sp.csr_array((csr.data, csr.indices, csr.indptr), shape=csr.shape)
    csr.indices[:] = csr.indices[::-1].copy()  # unsorted, duplicates possible: not canonical
    csr.has_sorted_indices = False
    before = (csr.data.copy(), csr.indices.copy(), csr.indptr.copy())
    TorchCSROperator(csr).matvec(np.ones((20, 1), np.float32))
    for a, b in zip((csr.data, csr.indices, csr.indptr), before):
        assert_array_equal(a, b)


@needs_torch
def test_padded_operator_equals_scipy_product():
    rng = np.random.default_rng(3)
    coo = _random_matrix(rng, 70, 90, density=0.08, empty_rows=[4], empty_cols=[5, 6])
    reference = sp.csr_array(coo, dtype=np.float64)
    op = PaddedOperator(coo)
    x = rng.standard_normal((90, 3)).astype(np.float32)
    y = rng.standard_normal((70, 3)).astype(np.float32)
    _assert_close_f32(op.matvec(x), reference @ x, abs(reference) @ np.abs(x))
    _assert_close_f32(op.rmatvec(y), reference.T @ y, abs(reference).T @ np.abs(y))


def test_padded_layout_reproduces_the_matrix():
    rng = np.random.default_rng(4)
    csr = sp.csr_array(_random_matrix(rng, 30, 25, density=0.2, empty_rows=[0]))
    indices, weights = padded_layout(csr)
    assert indices.shape == weights.shape == (30, np.diff(csr.indptr).max())
    rebuilt = sp.coo_array((weights.ravel(), (np.repeat(np.arange(30), indices.shape[1]), indices.ravel())),
                           shape=csr.shape).tocsr()
    assert abs(rebuilt - csr).max() == 0


def test_fast_operator_falls_back_to_scipy_without_torch(monkeypatch, caplog):
    import solvers.backends as backends

    monkeypatch.setattr(backends, "native_available", lambda: False)
    monkeypatch.setattr(backends, "torch_available", lambda: False)
    monkeypatch.setattr(backends, "_FALLBACK_LOGGED", False)
    monkeypatch.setattr(backends, "_CHOSEN", None)
    monkeypatch.delenv(backends.ENV_VARIABLE, raising=False)
    with caplog.at_level(logging.INFO, logger="solvers.backends"):
        op = fast_operator(sp.eye_array(4, format="csr"))
    assert type(op) is SparseOperator and op.backend == "scipy"
    assert "torch is not installed" in caplog.text
    with pytest.raises(OperatorError, match="needs torch"):
        TorchCSROperator(sp.eye_array(4, format="csr"))
    with pytest.raises(OperatorError, match="backend"):
        fast_operator(sp.eye_array(4, format="csr"), backend="cuda")


# -------------------------------------------------------------------------------- compaction


def test_column_compaction_round_trips():
    rng = np.random.default_rng(6)
    coo = _random_matrix(rng, 40, 100, density=0.02, empty_cols=list(range(0, 100, 3)))
    compacted, compaction = compact_columns(coo)
    reached = np.flatnonzero(np.asarray(abs(sp.csr_array(coo)).sum(axis=0)) > 0)
    assert_array_equal(compaction.columns, reached)
    assert compacted.shape == (40, reached.size) and compaction.n_columns == 100
    x = rng.standard_normal((100, 3))
    assert_allclose(compacted @ compaction.restrict(x), sp.csr_array(coo) @ x, rtol=1e-6, atol=1e-9)
    back = compaction.expand(compaction.restrict(x), fill=-7.0)
    assert_array_equal(back[reached], x[reached])
    assert np.all(np.delete(back, reached, axis=0) == -7.0)
    assert_array_equal(compaction.expand(compaction.restrict(x), fill=x), x)
    with pytest.raises(OperatorError, match="rows"):
        compaction.expand(x)
    identity = ColumnCompaction(np.arange(5), 5)
    assert identity.is_identity and identity.restrict(x[:5]) is not None


def test_compact_problem_gives_the_same_sart_iterates():
    rng = np.random.default_rng(7)
    coo = _random_matrix(rng, 60, 90, density=0.05, empty_cols=list(range(0, 90, 4)))
    m0 = rng.random((90, 3))
    mask = rng.random((90, 3)) < 0.1
    values = np.where(rng.random((90, 3)) < 0.5, 0.0, 1.0)
    lower = np.zeros((90, 1))
    full = Problem(coo, sp.csr_array(coo) @ m0, mask, values, lower, 1.0)
    compact, compaction = compact_problem(full, backend="scipy")
    assert compact.shape == (60, compaction.n_used) and compaction.n_used < 90
    x0 = np.where(mask, values, m0 * 0.5)
    a = SART(max_iter=15, tol=0).run(full, x0=x0).x
    b = SART(max_iter=15, tol=0).run(compact, x0=compaction.restrict(x0)).x
    assert_allclose(compaction.expand(b, fill=a), a, rtol=0, atol=1e-6)
    assert_allclose(np.delete(a, compaction.columns, axis=0), np.delete(np.clip(np.where(mask, values, x0), 0, 1),
                                                                         compaction.columns, axis=0))


# -------------------------------------------------------------------------------- SART kernel


def _sart_case(rng, m, n, fixed_fraction=0.05):
    coo = _random_matrix(rng, m, n, density=0.05, empty_rows=[1], empty_cols=[2, 5])
    m0 = rng.random((n, 3))
    mask = rng.random((n, 3)) < fixed_fraction
    values = np.where(rng.random((n, 3)) < 0.5, 0.0, 1.0)
    return coo, sp.csr_array(coo) @ m0, mask, values, np.where(mask, values, m0)


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_sart_kernel_equals_sart_on_a_random_problem(backend):
    if backend not in solvers.available_backends():
        pytest.skip(f"the {backend} backend is not available here")
    rng = np.random.default_rng(8)
    coo, target, mask, values, x0 = _sart_case(rng, 80, 120)
    problem = Problem(SparseOperator(coo, backend=backend), target, mask, values)
    kernel = SARTKernel(problem, relaxation=1.3)
    x = kernel.start(x0)
    for _ in range(12):
        kernel.step(x)
    on_scipy = Problem(SparseOperator(coo, backend="scipy"), target, mask, values)
    reference = SART(max_iter=12, tol=0, relaxation=1.3).run(on_scipy, x0=x0).x
    assert_allclose(kernel.solution(x), reference, rtol=0, atol=2e-6)
    gradient = kernel.gradient(x)
    expected = kernel.problem.gradient(x)
    assert_allclose(gradient, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())


@needs_torch
def test_sart_kernel_rejects_other_operators():
    problem = Problem(sp.eye_array(3, format="csr"), np.ones((3, 1)), None, None)
    with pytest.raises(OperatorError, match="TorchCSROperator"):
        SARTKernel(problem)
    with pytest.raises(OperatorError, match="relaxation"):
        SARTKernel(Problem(TorchCSROperator(sp.eye_array(3, format="csr")), np.ones((3, 1))), relaxation=2.0)


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_fast_kernel_equals_scipy_on_the_prototype(prototype_projection, backend):
    if backend not in solvers.available_backends():
        pytest.skip(f"the {backend} backend is not available here")
    P = prototype_projection.matrix
    default = solver_operator(prototype_projection)
    assert default.backend == solvers.available_backends()[0]  # the fastest installed: native
    assert solver_operator(prototype_projection) is default  # built once per projection
    op = default.with_backend(backend)
    rng = np.random.default_rng(9)
    panel = rng.random((P.shape[1], 3), dtype=np.float32)
    retina = rng.random((P.shape[0], 3), dtype=np.float32)
    P64 = P.astype(np.float64)
    _assert_close_f32(op.matvec(panel), P64 @ panel, P64 @ panel)
    _assert_close_f32(op.rmatvec(retina), P64.T @ retina, P64.T @ retina)
    # two iterations of the fused kernel equal SART's on scipy (the NumPy path) on the full
    # prototype problem
    mask = rng.random(panel.shape) < 0.002
    values = np.where(rng.random(panel.shape) < 0.5, 0.0, 1.0).astype(np.float32)
    problem = Problem(op, P @ panel, mask, values)
    kernel = SARTKernel(problem)
    assert kernel.backend == backend
    x = kernel.start(panel)
    kernel.step(kernel.step(x))
    on_scipy = Problem(SparseOperator(P, backend="scipy"), P @ panel, mask, values)
    reference = SART(max_iter=2, tol=0).run(on_scipy, x0=panel).x
    assert_allclose(kernel.solution(x), reference, rtol=0, atol=2e-6)


# -------------------------------------------------------------------------------- P builder


def _reference_trace(geometry, sampling):
    """Every ray on its own: the straightforward builder (COO, duplicates summed by scipy)."""
    q = sampling.focus_points_mm()
    u = np.asarray(sampling.pupil_offset_mm) + 0.5 * sampling.pupil_diameter_mm * pupil_samples_unit_disk(
        sampling.pupil_samples)
    d_e, d_l, f = geometry.eye_relief_mm, geometry.microlens_gap_mm, geometry.microlens_focal_length_mm
    slope = (q[:, None, :] - u[None, :, :]) / sampling.focus_distance_mm
    x_lens = u[None] + slope * d_e
    centre = geometry.lens_center(geometry.lens_index(x_lens, plane="lens"))
    row, col = geometry.pixel_index(x_lens + (slope - (x_lens - centre) / f) * d_l)
    hit = row >= 0
    retinal = np.broadcast_to(np.arange(q.shape[0])[:, None], hit.shape)
    S = u.shape[0]
    matrix = sp.csr_array((np.full(hit.sum(), 1.0 / S), (retinal[hit], (row * geometry.display_width_px + col)[hit])),
                          shape=(q.shape[0], geometry.display_width_px * geometry.display_height_px))
    matrix.sum_duplicates()
    return matrix


@pytest.mark.parametrize(
    "changes, kwargs",
    [
        ({}, {}),
        ({}, {"pupil_offset_mm": (1.1, -0.6), "pupil_samples": 36}),
        ({}, {"accommodation_mm": 250.0}),
        ({"display_orientation": "inverted"}, {}),
        ({"microlens_rotation_rad": 0.2, "microlens_offset_mm": (0.1, -0.2)}, {"pupil_samples": 16}),
    ],
)
def test_builder_equals_the_per_ray_reference(small_geometry, monkeypatch, changes, kwargs):
    geometry = small_geometry.replace(**changes)
    monkeypatch.setattr(projection_module, "_RAYS_PER_CHUNK", 3000)  # many chunks, partial last
    projection = build_projection(geometry, retina_shape=(23, 41), cache=False, **kwargs)
    expected = _reference_trace(geometry, projection.sampling)
    P = projection.matrix
    assert P.dtype == np.float32 and P.has_canonical_format
    assert_array_equal(P.indptr, expected.indptr)
    assert_array_equal(P.indices, expected.indices)
    assert_allclose(P.data, expected.data, rtol=1e-6)


def test_builder_reports_progress_over_all_rows(small_geometry):
    calls = []
    build_projection(small_geometry, retina_shape=(30, 40), cache=False, progress=lambda d, t: calls.append((d, t)))
    assert calls[-1] == (1200, 1200) and all(t == 1200 for _, t in calls)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)


# -------------------------------------------------------------------------------- eye box


def test_eyebox_grid_spans_the_eye_box(small_geometry):
    assert_array_equal(eyebox_pupil_grid(small_geometry, 1), [[0.0, 0.0]])
    grid = eyebox_pupil_grid(small_geometry, 9)
    reach = 0.5 * (small_geometry.eye_box_mm - small_geometry.pupil_diameter_mm)
    assert grid.shape == (9, 2)
    assert np.abs(grid).max() == pytest.approx(reach)
    assert len({tuple(p) for p in np.round(grid, 9)}) == 9
    with pytest.raises(ProjectionError, match="square number"):
        eyebox_pupil_grid(small_geometry, 8)


def test_eyebox_projection_equals_vstack_of_per_pupil_builds(small_geometry, tmp_path):
    offsets = [(0.0, 0.0), (1.0, 0.5), (-1.5, -1.2)]
    weights = np.array([0.5, 0.3, 0.2])
    options = dict(retina_shape=(12, 20), pupil_samples=16, cache_dir=tmp_path)
    blocks = [build_projection(small_geometry, pupil_offset_mm=o, **options) for o in offsets]
    eyebox = build_eyebox_projection(small_geometry, pupils=offsets, weights=weights, **options)
    expected = sp.vstack([b.matrix * np.float32(math.sqrt(w)) for b, w in zip(blocks, weights)], format="csr")
    assert eyebox.matrix.shape == (3 * 240, 160 * 90) and eyebox.matrix.dtype == np.float32
    assert (abs(eyebox.matrix - expected) > 1e-7).nnz == 0
    assert eyebox.from_cache and eyebox.n_pupils == 3  # the blocks are cached on their own
    assert_allclose(eyebox.pupil_offsets_mm, offsets)
    assert abs(eyebox.block(1).matrix - blocks[1].matrix).max() < 1e-7
    assert eyebox.matrix[eyebox.row_slice(2)].nnz == blocks[2].matrix.nnz
    # stacked target: sum_k w_k ||P_k m - r_k||^2 == ||P_stack m - stack(r)||^2
    rng = np.random.default_rng(10)
    panel = rng.random((90, 160, 3), dtype=np.float32)
    retinas = np.stack([b.retina_image(panel) for b in blocks])
    assert_allclose(eyebox.retina_image(panel), retinas, rtol=1e-5, atol=1e-6)
    target = eyebox.stack(retinas * 0.9)
    assert_allclose(eyebox.unstack(target), retinas * 0.9, rtol=1e-5, atol=1e-6)
    m = panel.reshape(-1, 3)
    lhs = sum(w * np.sum((b.matrix @ m - 0.9 * r.reshape(-1, 3)) ** 2) for b, w, r in zip(blocks, weights, retinas))
    assert np.sum((eyebox.matrix @ m - target) ** 2) == pytest.approx(lhs, rel=1e-4)


def test_eyebox_grid_build_and_errors(small_geometry):
    eyebox = build_eyebox_projection(small_geometry, pupils=9, retina_shape=(6, 8), pupil_samples=4, cache=False)
    assert eyebox.matrix.shape == (9 * 48, 160 * 90) and not eyebox.from_cache
    assert_allclose(eyebox.weights, np.ones(9))
    with pytest.raises(ProjectionError, match="weights"):
        build_eyebox_projection(small_geometry, pupils=4, weights=[1, 1, -1, 1], cache=False)
    with pytest.raises(ProjectionError, match="weights"):
        build_eyebox_projection(small_geometry, pupils=4, weights=[1, 1], cache=False)
    with pytest.raises(ProjectionError, match="pupils must be"):
        build_eyebox_projection(small_geometry, pupils=[1.0, 2.0], cache=False)
    with pytest.raises(ProjectionError, match="leaves the"):
        build_eyebox_projection(small_geometry, pupils=[(3.5, 0.0)], cache=False)
    with pytest.raises(ProjectionError, match="pupils="):
        build_eyebox_projection(small_geometry, pupils=1, pupil_offset_mm=(0.0, 0.0), cache=False)
    with pytest.raises(ProjectionError, match="retinas must have shape"):
        eyebox.stack(np.zeros((8, 6, 8, 3)))
    with pytest.raises(ProjectionError, match="pupil index"):
        eyebox.row_slice(9)


def test_eyebox_operator_is_the_fast_kernel(small_geometry):
    eyebox = build_eyebox_projection(small_geometry, pupils=4, retina_shape=(6, 8), pupil_samples=4,
                                     weights=[0.25] * 4, cache=False)
    op = solver_operator(eyebox)
    assert op.backend == solvers.available_backends()[0] and solver_operator(eyebox) is op
    x = np.random.default_rng(11).random((160 * 90, 3), dtype=np.float32)
    assert_allclose(op.matvec(x), eyebox.matrix @ x, rtol=1e-5, atol=1e-6)


def test_projection_operator_without_torch_is_scipy(small_geometry, monkeypatch):
    import solvers.backends as backends

    monkeypatch.setattr(backends, "native_available", lambda: False)
    monkeypatch.setattr(backends, "torch_available", lambda: False)
    monkeypatch.setattr(backends, "_CHOSEN", None)
    monkeypatch.delenv(backends.ENV_VARIABLE, raising=False)
    projection = build_projection(small_geometry, retina_shape=(5, 5), cache=False)
    assert isinstance(solver_operator(projection), solvers.SparseOperator)
    assert solver_operator(projection).backend == "scipy"
