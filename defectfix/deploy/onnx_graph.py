"""The ONNX graphs of the SART step (eq. S.5, S.6) and of the retinal image (eq. S.3).

:func:`sart_model` builds K unrolled SART iterations for one P and one defect map, with P, its
transpose, the weights and the defect mask as initializers (inputs: the current panel and the
target; output: the next panel); :func:`projection_model` the retinal image ``P m``;
:func:`save_model` writes either (with external data past 2 GiB). The bundle around them is
:mod:`defectfix.deploy.bundle`.

P is stored in a padded *gather layout* (:class:`GatherLayout`): every product ``P x`` is a
``Gather`` of ``x`` by a padded index table, a ``Mul`` by the matching coefficients and a
``ReduceSum`` over the padding axis, and ``P^T y`` the same with the transpose's table. No dense
P, no sparse tensors and no ``ScatterElements(add)`` (which onnxruntime runs on one thread):
gathers with repeated indices (many rays into one pixel) are ordinary gathers. Lines are grouped
in buckets of similar length so that padding stays below ``growth`` x the line's length, and
only the pixels that some ray reaches (the columns that :func:`solvers.compaction.compact_columns`
keeps, "active") are iterated; the others only get the bounds and the fixed values, as SART
gives them.

This module needs ``onnx`` (imported where a graph is built) and ``solvers`` (imported where a
layout is made), not torch; the runtime side needs neither.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..errors import DefectfixError

__all__ = [
    "DEFAULT_OPSET",
    "EXTERNAL_DATA_THRESHOLD_BYTES",
    "METADATA_PREFIX",
    "FORMAT_VERSION",
    "ONNX_TARGET_KINDS",
    "ExportError",
    "GatherLayout",
    "gather_layout",
    "sart_model",
    "projection_model",
    "save_model",
    "GraphBuilder",
    "float_tensor",
]

log = logging.getLogger(__name__)

#: ONNX opset of the exported graphs (Gather, Mul, ReduceSum with axes as an input, Clip, Where).
DEFAULT_OPSET = 17
#: Initializers above this many bytes go to an external-data file beside the model: protobuf
#: cannot serialize a message of 2 GiB or more. 64 MiB are left for the graph itself.
EXTERNAL_DATA_THRESHOLD_BYTES = 2**31 - 2**26
#: Prefix of the keys of the model's metadata block (``metadata_props``).
METADATA_PREFIX = "defectfix."
#: What the SART model's ``target`` input holds (its *kind*, not the correction target of
#: :data:`defectfix.pipeline.TARGETS`): the retinal target r (M_y, M_x, C), or a panel m0
#: (H, W, C) whose retinal image ``P m0`` is the target (computed inside the graph).
ONNX_TARGET_KINDS = ("retina", "panel")
#: Version of the models' metadata and of the bundle format.
FORMAT_VERSION = "1"
_WEIGHTS = ("full", "free")


class ExportError(DefectfixError):
    """An export request is invalid (shapes, options) or the model cannot be written."""


def _matrix_sha256(matrix: sp.csr_array) -> str:
    digest = hashlib.sha256(repr(matrix.shape).encode())
    for array in (matrix.indptr, matrix.indices, matrix.data):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


# --------------------------------------------------------------------------------------------
# Gather layout
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GatherLayout:
    """The nonzero lines (rows) of a CSR matrix as padded index / coefficient tables.

    Output position ``p`` of the product is line ``lines[p]`` of the matrix. Positions come in
    buckets, one table per bucket: ``index[b]`` (n_b, K_b) holds the (mapped) column indices of
    the bucket's lines, padded with index 0 and coefficient 0, and ``weight[b]`` (n_b, K_b) the
    coefficients. The product of bucket b is ``sum_k weight[b][:, k] * x[index[b][:, k]]``.

    Attributes
    ----------
    lines : ndarray of int64, shape (L,)
        Matrix line of each output position, bucket after bucket; empty lines are left out.
    index : tuple of ndarray of int32, shape (n_b, K_b)
    weight : tuple of ndarray of float32, shape (n_b, K_b)
    """

    lines: np.ndarray
    index: tuple = field(default=())
    weight: tuple = field(default=())

    @property
    def stored(self) -> int:
        """Table entries including padding."""
        return int(sum(i.size for i in self.index))

    @property
    def nnz(self) -> int:
        """Entries that are not padding (explicit zeros count as padding)."""
        return int(sum(np.count_nonzero(w) for w in self.weight))

    def apply(self, x: np.ndarray) -> np.ndarray:
        """The product in NumPy, shape (L, C) for ``x`` of shape (n, C) (a reference for tests)."""
        parts = [np.einsum("nk,nkc->nc", w, x[i]) for i, w in zip(self.index, self.weight)]
        return np.concatenate(parts) if parts else np.zeros((0,) + x.shape[1:], x.dtype)


def _buckets(counts: np.ndarray, growth: float) -> list[tuple[int, np.ndarray]]:
    """Group the lines with a positive count into (width, lines) buckets, narrowest first, so
    that every line in a bucket of width K has more than K / growth entries."""
    lines = np.flatnonzero(counts > 0)
    c = counts[lines]
    out = []
    while c.size:
        width = int(c.max())
        lower = int(width // growth) if growth > 1 else width - 1
        lower = min(lower, width - 1)
        take = c > lower
        out.append((width, lines[take]))
        lines, c = lines[~take], c[~take]
    return out[::-1]


def _bucket_order(matrix, growth: float) -> np.ndarray:
    """The nonempty lines of a CSR matrix in the order :func:`gather_layout` puts them."""
    buckets = _buckets(np.diff(sp.csr_array(matrix).indptr), growth)
    return np.concatenate([lines for _, lines in buckets]) if buckets else np.zeros(0, np.int64)


def gather_layout(matrix, *, index_map: np.ndarray | None = None, growth: float = 1.2) -> GatherLayout:
    """The padded gather layout of a CSR matrix's rows.

    Parameters
    ----------
    matrix : scipy.sparse CSR array or matrix, shape (L, n)
        Lines are bucketed by their stored length (duplicates summed or not: both give the same
        products).
    index_map : ndarray of int, shape (n,), optional
        New index of every column (e.g. its position among the active pixels); default identity.
        Every stored column must map to a nonnegative index.
    growth : float
        Bucket ratio (> 1): a line of length k sits in a bucket of width below ``growth * k``
        (and at least k), so padding is less than ``growth - 1`` of the entries.

    Returns
    -------
    GatherLayout

    Raises
    ------
    ExportError
        If ``growth <= 1`` or ``index_map`` maps a stored column to a negative index.

    Notes
    -----
    Each bucket is the solvers' padded layout (:func:`solvers.kernels.padded_layout`, ELL) of
    its lines: one table format, written once. The graph needs buckets on top of it because one
    ELL table is as wide as the longest line of P, and the lines of P differ several-fold in
    length; the solvers' torch operator iterates over all lines at once and needs none.
    """
    from solvers.kernels import padded_layout  # here: the runtime path imports no solvers

    if not growth > 1:
        raise ExportError(f"growth must be > 1, got {growth}")
    csr = sp.csr_array(matrix)
    indices = csr.indices.astype(np.int64)
    if index_map is not None:
        indices = np.asarray(index_map, dtype=np.int64)[indices]
        if indices.size and indices.min() < 0:
            raise ExportError("index_map sends a stored column to a negative index")
    if indices.size and indices.max() > np.iinfo(np.int32).max:
        raise ExportError("more than 2^31 columns: the int32 index tables cannot address them")
    columns = int(indices.max()) + 1 if indices.size else 1
    mapped = sp.csr_array((csr.data.astype(np.float32), indices, csr.indptr), shape=(csr.shape[0], columns))
    all_lines, tables, weights = [], [], []
    for width, lines in _buckets(np.diff(csr.indptr), growth):
        index, weight = padded_layout(mapped[lines], dtype=np.float32)
        # padded_layout sums stored duplicates first; keep the bucket's width all the same
        pad = ((0, 0), (0, width - index.shape[1]))
        all_lines.append(lines)
        tables.append(np.pad(index, pad).astype(np.int32))
        weights.append(np.pad(weight, pad))
    lines = np.concatenate(all_lines) if all_lines else np.zeros(0, dtype=np.int64)
    return GatherLayout(lines.astype(np.int64), tuple(tables), tuple(weights))


# --------------------------------------------------------------------------------------------
# Graph construction
# --------------------------------------------------------------------------------------------


class GraphBuilder:
    """A small helper around onnx.helper: named initializers and one node per call.

    Public so that other graphs over the same gather layout (the compiled correction's,
    :mod:`defectfix.compiled.onnx_graph`) are built the same way.
    """

    def __init__(self):
        self.nodes, self.initializers = [], []
        self._names: set[str] = set()
        self._shared: dict = {}

    def shared(self, key, base: str, make) -> str:
        """An initializer made once per ``key`` (``make()`` gives the array), e.g. the index
        tables every unrolled iteration reads."""
        if key not in self._shared:
            self._shared[key] = self.const(base, make())
        return self._shared[key]

    def _name(self, base: str) -> str:
        name, i = base, 1
        while name in self._names:
            i += 1
            name = f"{base}_{i}"
        self._names.add(name)
        return name

    def const(self, base: str, array) -> str:
        from onnx import numpy_helper

        name = self._name(base)
        self.initializers.append(numpy_helper.from_array(np.asarray(array), name))
        return name

    def op(self, op_type: str, *inputs: str, name: str | None = None, output: str | None = None,
           **attrs) -> str:
        from onnx import helper

        out = output or self._name(name or op_type.lower())
        if output:
            self._names.add(output)
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=out, **attrs))
        return out

    def shape(self, *dims: int) -> str:
        """A shared int64 constant holding ``dims`` (for Reshape; also the ReduceSum axes)."""
        return self.shared(("shape",) + dims, "shape_" + "x".join(str(d) for d in dims),
                           lambda: np.array(dims, dtype=np.int64))

    def product(self, layout: GatherLayout, x: str, channels: int, size: int, tag: str,
                name: str) -> str:
        """Nodes for ``layout`` applied to ``x``, channel-major: x is flat (C * size,) with entry
        ``c * size + i``; the result is (C, L). Per bucket one GatherElements into (C, K, n) (slot
        k of every line contiguous), a Mul by the (K, n) coefficients broadcast over the
        channels, and a ReduceSum over the K slots (summing whole rows of n values: several
        times faster in onnxruntime than reducing a short trailing axis). ``name`` names the
        layout's initializers (shared by every product with the same layout), ``tag`` the nodes."""
        C = channels
        channel_offset = (np.arange(C, dtype=np.int64) * size)[:, None, None]
        parts = []
        for b, (index, weight) in enumerate(zip(layout.index, layout.weight)):
            n, width = index.shape
            key = (id(layout), C, size, b)
            table = self.shared(("index",) + key, f"{name}_index_{b}", lambda: _int32(
                (index.T[None].astype(np.int64) + channel_offset).reshape(-1)))
            coefficients = self.shared(("weight",) + key, f"{name}_weight_{b}",
                                       lambda: np.ascontiguousarray(weight[:, 0] if width == 1 else weight.T))
            gathered = self.op("GatherElements", x, table, axis=0, name=f"{tag}_gather_{b}")
            if width == 1:  # one entry per line: no reduction
                gathered = self.op("Reshape", gathered, self.shape(C, n), name=f"{tag}_lines_{b}")
                parts.append(self.op("Mul", gathered, coefficients, name=f"{tag}_mul_{b}"))
                continue
            gathered = self.op("Reshape", gathered, self.shape(C, width, n), name=f"{tag}_slots_{b}")
            scaled = self.op("Mul", gathered, coefficients, name=f"{tag}_mul_{b}")
            parts.append(self.op("ReduceSum", scaled, self.shape(1), keepdims=0,
                                 name=f"{tag}_sum_{b}"))
        if len(parts) == 1:
            return parts[0]
        return self.op("Concat", *parts, axis=1, name=f"{tag}_concat")

    def model(self, name: str, inputs, outputs, *, opset: int, doc: str, metadata: dict):
        from onnx import helper

        from .. import __version__

        graph = helper.make_graph(self.nodes, name, inputs, outputs, self.initializers)
        opsets = [helper.make_opsetid("", opset)]
        model = helper.make_model(graph, opset_imports=opsets,
                                  ir_version=helper.find_min_ir_version_for(opsets),
                                  producer_name="defectfix", producer_version=__version__,
                                  doc_string=doc)
        helper.set_model_props(model, {METADATA_PREFIX + k: str(v) for k, v in metadata.items()})
        return model


def _int32(indices: np.ndarray) -> np.ndarray:
    if indices.size and indices.max() > np.iinfo(np.int32).max:
        raise ExportError("an index table passes 2^31 entries: the panel is too large for int32 "
                          "gather indices")
    return indices.astype(np.int32)


def float_tensor(name: str, shape) -> object:
    """A float32 graph input / output of ``shape`` (onnx ``ValueInfoProto``)."""
    from onnx import TensorProto, helper

    return helper.make_tensor_value_info(name, TensorProto.FLOAT, list(shape))


def _channel_major(lines: np.ndarray, channels: int) -> np.ndarray:
    """Flat interleaved indices ``line * C + c`` in channel-major order (c outer), int64."""
    return (lines[None, :].astype(np.int64) * channels
            + np.arange(channels, dtype=np.int64)[:, None]).reshape(-1)


@dataclass(frozen=True)
class _Layout:
    """Both gather layouts of P for the iteration over the active pixels."""

    active: np.ndarray            # (Na,) pixel of each active position
    rows: GatherLayout            # P on the active columns; indices = active positions
    columns: GatherLayout | None  # (lambda v o P)^T; indices = positions in rows.lines


def _check_matrix(matrix, panel_shape, retina_shape) -> sp.csr_array:
    if not sp.issparse(matrix):
        raise ExportError(f"P must be a scipy sparse matrix, got {type(matrix).__name__}")
    csr = sp.csr_array(matrix, dtype=np.float32)
    H, W = panel_shape
    rows, cols = retina_shape
    if csr.shape != (rows * cols, H * W):
        raise ExportError(f"P has shape {csr.shape} but the panel {H} x {W} and the retina "
                          f"{rows} x {cols} need {(rows * cols, H * W)}")
    return csr


def _layouts(csr: sp.csr_array, step: np.ndarray | None, growth: float) -> _Layout:
    """Active pixels, the row layout over them and (with ``step``) the scaled transpose layout.

    The active pixels are the columns the solvers' column compaction keeps, in the bucket order
    of the transpose's layout, so that ``P^T``'s output position i is active position i.
    """
    from solvers.compaction import compact_columns  # here: the runtime path imports no solvers

    compacted, compaction = compact_columns(csr)
    transpose = sp.csr_array(compacted.T)
    order = _bucket_order(transpose, growth)   # compact column of each active position
    active = compaction.columns[order]
    active_pos = np.empty(order.size, dtype=np.int64)
    active_pos[order] = np.arange(order.size)  # compact column -> active position
    rows = gather_layout(compacted, index_map=active_pos, growth=growth)
    if step is None:
        return _Layout(active, rows, None)
    row_pos = np.full(csr.shape[0], -1, dtype=np.int64)
    row_pos[rows.lines] = np.arange(rows.lines.size)
    # lambda v_n folded into column n's coefficients (the data scaled in place keeps every
    # stored entry, even where v_n = 0, so the bucketing matches ``active``)
    column_step = step[compaction.columns].astype(np.float32)
    scaled = sp.csr_array((transpose.data * np.repeat(column_step, np.diff(transpose.indptr)),
                           transpose.indices, transpose.indptr), shape=transpose.shape)
    columns = gather_layout(scaled, index_map=row_pos, growth=growth)
    if not np.array_equal(columns.lines, order):
        raise AssertionError("the transpose's gather layout does not follow the active pixels")
    return _Layout(active, rows, columns)


def sart_model(matrix, *, panel_shape, retina_shape, fixed_mask, fixed_values, iterations: int = 1,
               relaxation: float = 1.0, weights: str = "full", target: str = "retina",
               lower: float = 0.0, upper: float = 1.0, opset: int = DEFAULT_OPSET,
               metadata: dict | None = None, growth: float = 1.2):
    """The ONNX model of ``iterations`` SART iterations for one P and one defect map.

    Parameters
    ----------
    matrix : scipy.sparse matrix, shape (M, H*W)
        P (eq. S.3); pixel ``y * W + x`` as everywhere in defectfix.
    panel_shape : (int, int)
        (H, W).
    retina_shape : (int, int)
        (M_y, M_x), with M = M_y M_x.
    fixed_mask, fixed_values : ndarray, shape (H, W, C)
        Eq. S.4's D and d (bool mask, values in the bounds).
    iterations : int
        K >= 1 unrolled iterations.
    relaxation : float
        lambda in (0, 2) (1: the seed's eq. S.5).
    weights : {'full', 'free'}
        Row weights w as in :class:`solvers.SART`.
    target : {'retina', 'panel'}
        What the ``target`` input holds: 'retina' the target r, shape (M_y, M_x, C); 'panel' a
        panel m0, shape (H, W, C), whose retinal image P m0 is the target (the runtime's case:
        the resampled frame).
    lower, upper : float
        Bounds.
    opset : int
        ONNX opset (>= 13).
    metadata : dict, optional
        Extra ``defectfix.*`` metadata entries (geometry and defect map hashes, pupil).
    growth : float
        Bucket ratio of the gather layout (see :func:`gather_layout`).

    Returns
    -------
    onnx.ModelProto
        Inputs ``panel`` (H, W, C) float32, the current iterate, and ``target``; output
        ``next_panel`` (H, W, C) float32.

    Notes
    -----
    Exactly :class:`solvers.SART` run for K iterations from the input (``SART(max_iter=K,
    tol=0).run(problem, x0=panel)``), float32 throughout: the input is projected (clamped to
    the bounds, fixed entries set), then K times::

        m <- fix(clip(m - lambda v o (P^T (w o (P m - r)))))

    with w, v from :func:`solvers.sart_weights` (eq. S.6).

    Layout: only active pixels (columns of P with an entry) are iterated, channel-major (all
    of channel 0, then channel 1, ...), so each product is a GatherElements of 4-byte values,
    a Mul by the coefficients broadcast over the channels and a ReduceSum over the padding (the
    fastest form in onnxruntime on CPU; a row Gather of (C,) vectors followed by a Mul that
    broadcasts the trailing axis is several times slower). ``lambda v`` is folded into the
    transpose's coefficients; fixing and clamping is one Max and one Min with per-entry bounds
    (equal to the fixed value where fixed). The other pixels keep their projected input value,
    which is what SART gives them (v = 0): the output is one GatherElements from the
    concatenation (active iterate, fixed values, input), clamped.

    Raises
    ------
    ExportError
        For inconsistent shapes or options.
    """
    import solvers

    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise ExportError(f"iterations must be a positive integer, got {iterations!r}")
    if weights not in _WEIGHTS:
        raise ExportError(f"weights must be one of {_WEIGHTS}, got {weights!r}")
    if target not in ONNX_TARGET_KINDS:
        raise ExportError(f"target must be one of {ONNX_TARGET_KINDS}, got {target!r}")
    if not 0.0 < float(relaxation) < 2.0:
        raise ExportError(f"relaxation must lie in (0, 2), got {relaxation!r}")
    if not (np.isfinite(lower) and np.isfinite(upper) and lower <= upper):
        raise ExportError(f"bounds must be finite with lower <= upper, got {lower}, {upper}")
    if opset < 13:
        raise ExportError(f"opset must be >= 13 (ReduceSum with axes as an input), got {opset}")
    csr = _check_matrix(matrix, panel_shape, retina_shape)
    H, W = (int(v) for v in panel_shape)
    M_y, M_x = (int(v) for v in retina_shape)
    mask = np.asarray(fixed_mask, dtype=bool)
    if mask.ndim != 3 or mask.shape[:2] != (H, W):
        raise ExportError(f"fixed_mask must have shape ({H}, {W}, C), got {mask.shape}")
    C = mask.shape[2]
    values = np.asarray(fixed_values, dtype=np.float32)
    if values.shape != mask.shape:
        raise ExportError(f"fixed_values must have shape {mask.shape}, got {values.shape}")
    values = np.where(mask, values, np.float32(0))
    if np.any(mask & ((values < lower) | (values > upper))):
        raise ExportError(f"fixed values must lie in the bounds [{lower}, {upper}]")
    N, M = H * W, M_y * M_x

    problem = solvers.Problem(csr, np.zeros((M, C), np.float32), mask.reshape(N, C),
                              values.reshape(N, C), lower=float(lower), upper=float(upper))
    w, v = solvers.sart_weights(problem.operator, dtype=np.float32,
                                free_mask=problem.free_mask if weights == "free" else None)
    step = (np.float32(relaxation) * v[:, 0]).astype(np.float32)
    layout = _layouts(problem.operator.matrix, step, growth)
    Na, Mr = layout.active.size, layout.rows.lines.size

    g = GraphBuilder()
    x = g.op("Reshape", "panel", g.shape(N * C), name="panel_flat")
    fixed_flat = np.flatnonzero(mask.reshape(-1))
    active_flat = _channel_major(layout.active, C)          # (C * Na,) entries of the active pixels
    is_active = np.zeros(N * C, dtype=bool)
    is_active[active_flat] = True
    fixed_inactive = fixed_flat[~is_active[fixed_flat]]
    sources = []  # what the output gathers from, in this order: active, fixed inactive, input
    if Na:
        gather_active = g.const("active_entries", _int32(active_flat))
        # fix(clip(.)) of the active entries: Max then Min with per-entry bounds
        mask_a, values_a = mask.reshape(-1)[active_flat], values.reshape(-1)[active_flat]
        low_a = g.const("lower_active", np.where(mask_a, values_a, np.float32(lower)).astype(np.float32))
        high_a = g.const("upper_active", np.where(mask_a, values_a, np.float32(upper)).astype(np.float32))
        xa = g.op("GatherElements", x, gather_active, axis=0, name="active_start_raw")
        xa = g.op("Min", g.op("Max", xa, low_a, name="active_start_low"), high_a, name="active_start")
        if target == "panel":
            t = g.op("Reshape", "target", g.shape(N * C), name="target_flat")
            t = g.op("GatherElements", t, gather_active, axis=0, name="target_active")
            t = g.product(layout.rows, t, C, Na, "target_P", "P")
        else:
            t = g.op("Reshape", "target", g.shape(M * C), name="target_flat")
            t = g.op("GatherElements", t, g.const("kept_rows", _int32(_channel_major(layout.rows.lines, C))),
                     axis=0, name="target_kept")
            t = g.op("Reshape", t, g.shape(C, Mr), name="target_rows")
        row_w = np.ascontiguousarray(w[layout.rows.lines].T)  # (1, Mr) or (C, Mr)
        row_w = g.const("row_weights", row_w)
        for k in range(1, int(iterations) + 1):
            y = g.product(layout.rows, xa, C, Na, f"it{k}_P", "P")
            weighted = g.op("Mul", g.op("Sub", y, t, name=f"it{k}_residual"), row_w,
                            name=f"it{k}_weighted")
            weighted = g.op("Reshape", weighted, g.shape(C * Mr), name=f"it{k}_weighted_flat")
            correction = g.op("Reshape", g.product(layout.columns, weighted, C, Mr, f"it{k}_PT", "PT"),
                              g.shape(C * Na), name=f"it{k}_correction")
            xa = g.op("Sub", xa, correction, name=f"it{k}_update")
            xa = g.op("Min", g.op("Max", xa, low_a, name=f"it{k}_low"), high_a, name=f"it{k}_fixed")
        sources.append(xa)
    if fixed_inactive.size:
        sources.append(g.const("fixed_values_inactive", values.reshape(-1)[fixed_inactive]))
    # Output entry e reads the active iterate, its fixed value or the input entry itself, from
    # the concatenation of the three; one Clip then clamps the input entries (the others are
    # already in the bounds, so it leaves them as they are).
    source = np.arange(N * C, dtype=np.int64) + C * Na + fixed_inactive.size
    source[active_flat] = np.arange(C * Na)
    source[fixed_inactive] = C * Na + np.arange(fixed_inactive.size)
    out = x
    if sources:
        out = g.op("Concat", *sources, x, axis=0, name="sources")
        out = g.op("GatherElements", out, g.const("output_entries", _int32(source)), axis=0,
                   name="assembled")
    out = g.op("Clip", out, g.const("lower", np.float32(lower)), g.const("upper", np.float32(upper)),
               name="next_flat")
    g.op("Reshape", out, g.shape(H, W, C), output="next_panel")

    target_shape = (H, W, C) if target == "panel" else (M_y, M_x, C)
    info = {
        "format_version": FORMAT_VERSION,
        "model": "sart",
        "opset": opset,
        "iterations": int(iterations),
        "relaxation": float(relaxation),
        "weights": weights,
        "target": target,
        "lower": float(lower),
        "upper": float(upper),
        "panel_shape": json.dumps([H, W, C]),
        "retina_shape": json.dumps([M_y, M_x]),
        "projection_nnz": int(csr.nnz),
        "projection_sha256": _matrix_sha256(csr),
        "active_pixels": int(Na),
        "fixed_subpixels": int(mask.sum()),
        **(metadata or {}),
    }
    doc = (f"defectfix: {iterations} SART iteration(s) (Lanman & Luebke 2013, eq. S.5/S.6) for a "
           f"{W} x {H} panel with {int(mask.sum())} fixed sub-pixels; target = {target}.")
    return g.model("defectfix_sart", [float_tensor("panel", (H, W, C)), float_tensor("target", target_shape)],
                   [float_tensor("next_panel", (H, W, C))], opset=opset, doc=doc, metadata=info)


def projection_model(matrix, *, panel_shape, retina_shape, channels: int = 3,
                     opset: int = DEFAULT_OPSET, metadata: dict | None = None, growth: float = 1.2):
    """The ONNX model of the retinal image ``r = P m`` (eq. S.3).

    Input ``panel`` (H, W, C) float32; output ``retina`` (M_y, M_x, C) float32 (0 for retinal
    samples no pixel reaches). Same gather layout as :func:`sart_model`.
    """
    csr = _check_matrix(matrix, panel_shape, retina_shape)
    H, W = (int(v) for v in panel_shape)
    M_y, M_x = (int(v) for v in retina_shape)
    N, M, C = H * W, M_y * M_x, int(channels)
    layout = _layouts(csr, None, growth)
    Na, Mr = layout.active.size, layout.rows.lines.size
    g = GraphBuilder()
    x = g.op("Reshape", "panel", g.shape(N * C), name="panel_flat")
    x = g.op("GatherElements", x, g.const("active_entries", _int32(_channel_major(layout.active, C))),
             axis=0, name="active")
    y = g.product(layout.rows, x, C, Na, "P", "P") if Na else g.const("no_rows", np.zeros((C, 0), np.float32))
    y = g.op("Reshape", g.op("Transpose", y, perm=[1, 0], name="rows_interleaved"),
             g.shape(Mr * C), name="rows_flat")
    y = g.op("Concat", y, g.const("zero", np.zeros(1, np.float32)), axis=0, name="with_zero")
    # entry (m, c) of the retina reads row position q of m, or the zero for rows without entries
    q = np.full(M, -1, dtype=np.int64)
    q[layout.rows.lines] = np.arange(Mr)
    index = np.where(q[:, None] >= 0, q[:, None] * C + np.arange(C), Mr * C).reshape(-1)
    y = g.op("GatherElements", y, g.const("retina_entries", _int32(index)), axis=0, name="retina_flat")
    g.op("Reshape", y, g.shape(M_y, M_x, C), output="retina")
    info = {
        "format_version": FORMAT_VERSION,
        "model": "projection",
        "opset": opset,
        "panel_shape": json.dumps([H, W, C]),
        "retina_shape": json.dumps([M_y, M_x]),
        "projection_nnz": int(csr.nnz),
        "projection_sha256": _matrix_sha256(csr),
        **(metadata or {}),
    }
    return g.model("defectfix_projection", [float_tensor("panel", (H, W, C))],
                   [float_tensor("retina", (M_y, M_x, C))], opset=opset,
                   doc=f"defectfix: retinal image r = P m (eq. S.3) of a {W} x {H} panel.",
                   metadata=info)


def _initializer_bytes(model) -> int:
    return int(sum(t.ByteSize() for t in model.graph.initializer))


def save_model(model, path, *, external_data_threshold_bytes: int = EXTERNAL_DATA_THRESHOLD_BYTES,
               check: bool = True) -> list[Path]:
    """Write a model; its initializers go to ``<name>.data`` beside it when they pass the threshold.

    Parameters
    ----------
    model : onnx.ModelProto
        Modified in place when external data is used (tensors then point to the file).
    path : path
    external_data_threshold_bytes : int
        Above this many bytes of initializers, write them to an external-data file, named
        relative to the model so the pair loads from any working directory (onnxruntime
        resolves it against the model's folder) and can be moved together.
    check : bool
        Run ``onnx.checker.check_model`` on the written file.

    Returns
    -------
    list of Path
        The files written (the model, and the data file if any).
    """
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data_path = path.with_name(path.name + ".data")
    if data_path.exists():
        data_path.unlink()  # onnx appends to an existing data file
    size = _initializer_bytes(model)
    if size > external_data_threshold_bytes:
        onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                        location=data_path.name, size_threshold=1024)
        written = [path, data_path]
        log.info("wrote %s with %.1f MB of external data in %s", path, size / 1e6, data_path.name)
    else:
        onnx.save_model(model, str(path))
        written = [path]
    if check:
        onnx.checker.check_model(str(path))
    return written


