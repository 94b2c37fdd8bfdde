"""The one sparse operator type, the seam that picks its product backend, and the package's
import graph.

Oracles: scipy's own CSR products ``P @ X`` and ``P.T @ Y`` in float64 on the caller's matrix;
for the import graph, the ``import`` statements of solvers/*.py read with ``ast``.
"""

from __future__ import annotations

import ast
import logging
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from numpy.testing import assert_allclose, assert_array_equal

import solvers
import solvers.backends as backends
from solvers import SparseOperator, dottest, fast_operator
from solvers.errors import OperatorError

PACKAGE = Path(solvers.__file__).resolve().parent


def _matrix(seed=0, m=30, n=40, empty_cols=(0, 5, 39)):
    rng = np.random.default_rng(seed)
    dense = rng.uniform(size=(m, n)) * (rng.uniform(size=(m, n)) < 0.2)
    dense[:, list(empty_cols)] = 0.0
    return sp.csr_array(dense)


class CountingBackend(backends.ScipyBackend):
    """A backend that is scipy, counting its products: stands in for a new (native) one."""

    name = "counting"
    products = 0

    def matmul(self, handle, csr, a):
        type(self).products += 1
        return super().matmul(handle, csr, a)


@pytest.fixture
def counting(monkeypatch):
    monkeypatch.setitem(backends._FACTORIES, "counting", CountingBackend)
    monkeypatch.setattr(backends, "PREFERENCE", ("counting",) + backends.PREFERENCE)
    monkeypatch.setattr(backends, "_CHOSEN", None)
    monkeypatch.delenv(backends.ENV_VARIABLE, raising=False)
    CountingBackend.products = 0
    return CountingBackend


# ---------------------------------------------------------------------------------------------
# The seam


def test_a_new_backend_plugs_into_the_seam_and_becomes_the_default(counting):
    matrix = _matrix()
    assert backends.select_backend() == "counting"
    op = fast_operator(matrix)
    assert type(op) is SparseOperator and op.backend == "counting"
    x = np.random.default_rng(1).standard_normal((40, 3)).astype(np.float32)
    assert_allclose(op.matvec(x), matrix @ x.astype(np.float64), rtol=1e-5, atol=1e-6)
    assert counting.products == 1
    # the solvers use it, compacted operator included
    problem = solvers.Problem(op, op.matvec(np.full((40, 3), 0.5, np.float32)))
    result = solvers.solve(problem, "sart", max_iter=3, tol=0.0)
    assert counting.products >= 1 + 2 * 3 and result.state.operator.backend == "counting"
    assert result.state.operator.shape == (30, 37)


def test_explicit_choice_environment_and_set_backend(counting, monkeypatch):
    assert backends.select_backend("scipy") == "scipy"
    monkeypatch.setenv(backends.ENV_VARIABLE, "scipy")
    assert backends.select_backend() == "scipy" and fast_operator(_matrix()).backend == "scipy"
    backends.set_backend("counting")
    assert backends.select_backend() == "counting"  # set_backend wins over the environment
    backends.set_backend(None)
    assert backends.select_backend() == "scipy"
    monkeypatch.setenv(backends.ENV_VARIABLE, "auto")
    assert backends.select_backend() == "counting"
    monkeypatch.setenv(backends.ENV_VARIABLE, "cuda")
    with pytest.raises(OperatorError, match="backend must be one of"):
        backends.select_backend()
    with pytest.raises(OperatorError, match="backend must be one of"):
        backends.set_backend("cuda")
    assert backends.available_backends()[0] == "counting"


@pytest.mark.parametrize("torch_there", [True, False])
def test_fallback_is_logged_once(monkeypatch, caplog, torch_there):
    monkeypatch.setattr(backends, "native_available", lambda: False)
    if not torch_there:
        monkeypatch.setattr(backends, "torch_available", lambda: False)
    elif not backends.torch_available():
        pytest.skip("torch not installed")
    monkeypatch.setattr(backends, "_FALLBACK_LOGGED", False)
    monkeypatch.setattr(backends, "_CHOSEN", None)
    monkeypatch.delenv(backends.ENV_VARIABLE, raising=False)
    expected = "torch" if torch_there else "scipy"
    with caplog.at_level(logging.INFO, logger="solvers.backends"):
        assert backends.select_backend() == expected
        assert backends.select_backend() == expected
        assert fast_operator(_matrix()).backend == expected
    assert caplog.text.count("slower") == 1, caplog.text
    assert "native kernels are not built" in caplog.text
    assert ("torch is not installed" in caplog.text) is (not torch_there)
    assert f"use the {expected} backend" in caplog.text
    with pytest.raises(OperatorError, match="native kernels are not built"):
        backends.select_backend("native")
    if not torch_there:
        with pytest.raises(OperatorError, match="needs torch"):
            backends.select_backend("torch")


def test_native_is_the_default_where_it_is_built(monkeypatch):
    if not backends.native_available():
        pytest.skip("native kernels not built")
    monkeypatch.setattr(backends, "_CHOSEN", None)
    monkeypatch.delenv(backends.ENV_VARIABLE, raising=False)
    assert backends.PREFERENCE == ("native", "torch", "scipy")
    assert backends.select_backend() == "native"
    matrix = _matrix()
    assert fast_operator(matrix).backend == "native"
    # a plain scipy P handed to a Problem gets the native backend, once per matrix
    first, second = solvers.Problem(matrix, np.ones((30, 3))), solvers.Problem(matrix, np.ones((30, 1)))
    assert first.operator.backend == "native" and first.operator is second.operator
    # the explicit settings win: environment, then set_backend
    monkeypatch.setenv(backends.ENV_VARIABLE, "scipy")
    assert solvers.Problem(matrix, np.ones((30, 3))).operator.backend == "scipy"
    backends.set_backend("native")
    try:
        assert solvers.Problem(matrix, np.ones((30, 3))).operator is first.operator
    finally:
        backends.set_backend(None)


# ---------------------------------------------------------------------------------------------
# One operator type


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_compacted_operator_shares_the_arrays_and_equals_scipy(dtype):
    matrix = _matrix(2)
    op = SparseOperator(matrix, dtype=dtype)
    small, compaction = op.compacted()
    assert op.compacted()[0] is small  # cached
    assert_array_equal(compaction.columns, np.setdiff1d(np.arange(40), [0, 5, 39]))
    assert small.shape == (30, 37) and small.dtype == dtype and small.backend == op.backend
    assert np.shares_memory(small.matrix.data, op.matrix.data)
    assert np.shares_memory(small.matrix.indptr, op.matrix.indptr)
    # P^T: only a new indptr
    assert np.shares_memory(small._transpose().data, op._transpose().data)
    assert np.shares_memory(small._transpose().indices, op._transpose().indices)
    dense = matrix.toarray()[:, compaction.columns]
    rng = np.random.default_rng(3)
    x = rng.standard_normal((37, 2)).astype(dtype)
    y = rng.standard_normal((30, 2)).astype(dtype)
    tol = 1e-5 if dtype == np.float32 else 1e-12
    assert_allclose(small.matvec(x), dense @ x, rtol=tol, atol=tol)
    assert_allclose(small.rmatvec(y), dense.T @ y, rtol=tol, atol=tol)
    assert dottest(small, rng=0)
    assert_allclose(op.col_sums(), matrix.toarray().sum(axis=0), rtol=1e-6)
    assert small.compacted()[0] is small  # nothing left to drop
    other = op.astype(np.float64 if dtype == np.float32 else np.float32)
    assert other.astype(dtype) is op and other.backend == op.backend
    assert SparseOperator(matrix, compact=False).compacted()[1].is_identity


def test_compaction_is_skipped_where_the_index_copy_costs_more_than_it_spares(monkeypatch):
    from solvers import compaction as compaction_module
    from solvers.compaction import SPARED_BYTES_PER_COLUMN, ColumnCompaction

    rng = np.random.default_rng(8)
    dense = rng.uniform(size=(60, 50)) * (rng.uniform(size=(60, 50)) < 0.5)
    dense[:, [4, 17]] = 0.0
    matrix = sp.csr_array(dense.astype(np.float32))
    copy, spared = matrix.nnz * 4, 2 * SPARED_BYTES_PER_COLUMN
    assert copy > spared  # about 1500 entries' indices against two dropped columns
    # a small copy is made whatever it spares
    assert_array_equal(ColumnCompaction.for_solving(matrix).columns, np.setdiff1d(np.arange(50), [4, 17]))
    monkeypatch.setattr(compaction_module, "COPY_ALWAYS_BYTES", 0)
    assert ColumnCompaction.for_solving(matrix).is_identity
    wide = sp.hstack([matrix, sp.csr_array((60, copy // SPARED_BYTES_PER_COLUMN + 1), dtype=np.float32)])
    assert ColumnCompaction.for_solving(sp.csr_array(wide)).n_used == 48  # sparing more: compacted
    # the same iterates on all columns as on the reached ones (the others keep their start)
    target = dense @ rng.uniform(size=(50, 3))
    mask = np.zeros((50, 3), bool)
    mask[[1, 9], 0] = True
    values = np.full((50, 3), 0.25)
    full = solvers.Problem(SparseOperator(matrix), target, mask, values)
    assert full.operator.compacted()[1].is_identity
    monkeypatch.setattr(compaction_module, "COPY_ALWAYS_BYTES", 2**40)
    compact = solvers.Problem(SparseOperator(matrix), target, mask, values)
    assert compact.operator.compacted()[1].n_used == 48
    for method in ("sart", "pg"):
        a = solvers.solve(full, method, max_iter=15, tol=0.0)
        b = solvers.solve(compact, method, max_iter=15, tol=0.0)
        assert_array_equal(a.x, b.x)
        assert a.objective == pytest.approx(b.objective, rel=1e-12)


def test_operator_pickles_with_its_backend(counting):
    import pickle

    op = fast_operator(_matrix(4))
    x = np.random.default_rng(5).standard_normal((40, 2)).astype(np.float32)
    expected = op.matvec(x)
    small, _ = op.compacted()
    copy = pickle.loads(pickle.dumps(op))
    assert copy.backend == "counting" and copy.shape == op.shape
    assert_array_equal(copy.matvec(x), expected)
    assert copy.compacted()[0].shape == small.shape


def test_operator_never_changes_the_callers_matrix():
    coo = sp.coo_array((np.ones(4), ([0, 0, 1, 1], [2, 2, 0, 1])), shape=(2, 3))
    csr = sp.csr_array((coo.data, coo.col, np.array([0, 2, 4])), shape=(2, 3))  # duplicates
    before = (csr.data.copy(), csr.indices.copy(), csr.indptr.copy())
    op = SparseOperator(csr, dtype=np.float64)
    assert_allclose(op.matvec(np.ones(3)), [2.0, 2.0])
    for a, b in zip((csr.data, csr.indices, csr.indptr), before):
        assert_array_equal(a, b)
    with pytest.raises(OperatorError, match="SparseOperator needs a scipy sparse"):
        SparseOperator(np.ones((2, 2)))


# ---------------------------------------------------------------------------------------------
# Import graph


def _imports():
    """Module -> modules of the package it imports (anywhere in the file, lazy ones too)."""
    modules = {p.stem: p for p in PACKAGE.glob("*.py")}
    edges = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                heads = [node.module] if node.module else [a.name for a in node.names]
                targets |= {h.split(".")[0] for h in heads}
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("solvers."):
                targets.add(node.module.split(".")[1])
            elif isinstance(node, ast.Import):
                targets |= {a.name.split(".")[1] for a in node.names
                            if a.name.startswith("solvers.")}
        edges[name] = {t for t in targets if t in modules and t != name}
    return edges


def _cycle(edges):
    """A list of modules that import each other in a circle, or None."""
    state = {}

    def visit(node, path):
        state[node] = "open"
        for nxt in sorted(edges[node]):
            if state.get(nxt) == "open":
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt, path + [nxt])
                if found:
                    return found
        state[node] = "done"
        return None

    for start in sorted(edges):
        if start not in state:
            found = visit(start, [start])
            if found:
                return found
    return None


def test_cycle_finder_finds_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_circles_in_solvers():
    edges = _imports()
    assert _cycle({k: v - {"__init__"} for k, v in edges.items()}) is None
    assert "registry" not in edges["plugins"]  # plugins discover, the registry registers
    for low in ("operators", "backends", "compaction", "constraints", "problem"):
        assert not edges[low] & {"base", "sart", "kernels", "registry"}, low
    source = "\n".join(p.read_text() for p in PACKAGE.glob("*.py"))
    assert "defectfix" not in {n.split(".")[0] for n in _all_imported_names(source)}


def _all_imported_names(source):
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("block", [1, 5, 1 << 22])
def test_row_and_column_sums_in_blocks_are_scipys_bit_for_bit(monkeypatch, dtype, block):
    from solvers import operators

    monkeypatch.setattr(operators, "_ROW_SUM_ENTRIES", block)
    matrix = _random_matrix_with_empty_lines(dtype)
    op = SparseOperator(matrix, dtype=dtype)
    csr = sp.csr_array(matrix, dtype=dtype)
    for got, expected in ((op.row_sums(), csr.sum(axis=1, dtype=np.float64)),
                          (op.col_sums(), sp.csr_array(csr.T).sum(axis=1, dtype=np.float64))):
        assert got.dtype == dtype
        assert_array_equal(got, np.asarray(expected).reshape(-1).astype(dtype))
    empty = SparseOperator(sp.csr_array((0, 4), dtype=dtype), dtype=dtype)
    assert empty.row_sums().shape == (0,)
    assert_array_equal(empty.col_sums(), np.zeros(4, dtype))


def _random_matrix_with_empty_lines(dtype):
    rng = np.random.default_rng(12)
    dense = rng.uniform(size=(37, 23)) * (rng.uniform(size=(37, 23)) < 0.3)
    dense[[0, 9, 10, 36]] = 0.0
    dense[:, [2, 22]] = 0.0
    dense[5] = rng.uniform(size=23)  # a full row: longer than a small block
    return sp.csr_array(dense.astype(dtype))
