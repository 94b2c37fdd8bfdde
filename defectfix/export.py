"""ONNX export of the SART step (eq. S.5, S.6) for a fixed panel, and the runtime bundle.

A headset runtime has one defect map per panel and new content every frame. This module writes
what it needs: ``sart.onnx``, K unrolled SART iterations with P, its transpose, the weights and
the defect mask as initializers (inputs: the current panel and the target; output: the next
panel), ``project.onnx`` (the retinal image ``P m``, to measure what the eye sees), the GLSL
shaders with every uniform's value in ``uniforms.json``, and a README (:func:`write_bundle`).
:mod:`defectfix.runtime` runs the bundle with onnxruntime and moderngl only.

P is stored in a padded *gather layout* (:class:`GatherLayout`): every product ``P x`` is a
``Gather`` of ``x`` by a padded index table, a ``Mul`` by the matching coefficients and a
``ReduceSum`` over the padding axis, and ``P^T y`` the same with the transpose's table. No dense
P, no sparse tensors and no ``ScatterElements(add)`` (which onnxruntime runs on one thread):
gathers with repeated indices (many rays into one pixel) are ordinary gathers. Lines are grouped
in buckets of similar length so that padding stays below ``growth`` x the line's length, and
only the pixels that some ray reaches (nonzero column sums, "active") are iterated; the others
only get the bounds and the fixed values, as SART gives them.

This module needs ``onnx`` (not torch); the runtime side needs neither.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .errors import DefectfixError

__all__ = [
    "DEFAULT_OPSET",
    "EXTERNAL_DATA_THRESHOLD_BYTES",
    "METADATA_PREFIX",
    "TARGETS",
    "ExportError",
    "ExportResult",
    "GatherLayout",
    "gather_layout",
    "sart_model",
    "projection_model",
    "save_model",
    "export_sart",
    "write_bundle",
    "geometry_sha256",
    "defects_sha256",
]

log = logging.getLogger(__name__)

#: ONNX opset of the exported graphs (Gather, Mul, ReduceSum with axes as an input, Clip, Where).
DEFAULT_OPSET = 17
#: Initializers above this many bytes go to an external-data file beside the model: protobuf
#: cannot serialize a message of 2 GiB or more. 64 MiB are left for the graph itself.
EXTERNAL_DATA_THRESHOLD_BYTES = 2**31 - 2**26
#: Prefix of the keys of the model's metadata block (``metadata_props``).
METADATA_PREFIX = "defectfix."
#: What the model's ``target`` input holds: the retinal target r (M_y, M_x, C), or a panel m0
#: (H, W, C) whose retinal image ``P m0`` is the target (computed inside the graph).
TARGETS = ("retina", "panel")
_FORMAT_VERSION = "1"
_WEIGHTS = ("full", "free")


class ExportError(DefectfixError):
    """An export request is invalid (shapes, options) or the model cannot be written."""


# --------------------------------------------------------------------------------------------
# Hashes for the metadata block
# --------------------------------------------------------------------------------------------


def geometry_sha256(geometry) -> str:
    """SHA-256 of every field of a :class:`~defectfix.optics.DisplayGeometry` that changes the
    optics (:meth:`~defectfix.optics.DisplayGeometry.key`; the name is left out)."""
    return hashlib.sha256(geometry.key().encode()).hexdigest()


def defects_sha256(fixed_mask, fixed_values) -> str:
    """SHA-256 of a defect map as the solver sees it: the fixed mask and the fixed values
    (float32, zero where not fixed), with their shape. Independent of the file format."""
    mask = np.ascontiguousarray(fixed_mask, dtype=bool)
    values = np.where(mask, np.asarray(fixed_values, dtype=np.float32), np.float32(0))
    digest = hashlib.sha256(repr(mask.shape).encode())
    digest.update(mask.tobytes())
    digest.update(np.ascontiguousarray(values, dtype="<f4").tobytes())
    return digest.hexdigest()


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


def gather_layout(matrix, *, index_map: np.ndarray | None = None, growth: float = 1.2) -> GatherLayout:
    """The padded gather layout of a CSR matrix's rows.

    Parameters
    ----------
    matrix : scipy.sparse CSR array or matrix, shape (L, n)
        Used as stored (duplicates summed or not: both give the same products).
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
    """
    if not growth > 1:
        raise ExportError(f"growth must be > 1, got {growth}")
    csr = sp.csr_array(matrix)
    indptr, indices = csr.indptr.astype(np.int64), csr.indices.astype(np.int64)
    data = csr.data.astype(np.float32)
    if index_map is not None:
        indices = np.asarray(index_map, dtype=np.int64)[indices]
        if indices.size and indices.min() < 0:
            raise ExportError("index_map sends a stored column to a negative index")
    if indices.size and indices.max() > np.iinfo(np.int32).max:
        raise ExportError("more than 2^31 columns: the int32 index tables cannot address them")
    counts = np.diff(indptr)
    all_lines, tables, weights = [], [], []
    for width, lines in _buckets(counts, growth):
        starts = indptr[lines]
        n_entries = counts[lines]
        slot = np.repeat(np.arange(lines.size), n_entries)
        offset = np.arange(int(n_entries.sum())) - np.repeat(np.cumsum(n_entries) - n_entries, n_entries)
        source = np.repeat(starts, n_entries) + offset
        index = np.zeros((lines.size, width), dtype=np.int32)
        weight = np.zeros((lines.size, width), dtype=np.float32)
        index[slot, offset] = indices[source]
        weight[slot, offset] = data[source]
        all_lines.append(lines)
        tables.append(index)
        weights.append(weight)
    lines = np.concatenate(all_lines) if all_lines else np.zeros(0, dtype=np.int64)
    return GatherLayout(lines.astype(np.int64), tuple(tables), tuple(weights))


# --------------------------------------------------------------------------------------------
# Graph construction
# --------------------------------------------------------------------------------------------


class _Graph:
    """A small helper around onnx.helper: named initializers and one node per call."""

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

        from . import __version__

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


def _tensor(name: str, shape) -> object:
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
    """Active pixels, the row layout over them and (with ``step``) the scaled transpose layout."""
    transpose = sp.csr_array(csr.T)
    active = np.concatenate([lines for _, lines in _buckets(np.diff(transpose.indptr), growth)]
                            or [np.zeros(0, np.int64)])
    active_pos = np.full(csr.shape[1], -1, dtype=np.int64)
    active_pos[active] = np.arange(active.size)
    rows = gather_layout(csr, index_map=active_pos, growth=growth)
    if step is None:
        return _Layout(active, rows, None)
    row_pos = np.full(csr.shape[0], -1, dtype=np.int64)
    row_pos[rows.lines] = np.arange(rows.lines.size)
    # lambda v_n folded into column n's coefficients (the data scaled in place keeps every
    # stored entry, even where v_n = 0, so the bucketing matches ``active``)
    scaled = sp.csr_array((transpose.data * np.repeat(step.astype(np.float32), np.diff(transpose.indptr)),
                           transpose.indices, transpose.indptr), shape=transpose.shape)
    columns = gather_layout(scaled, index_map=row_pos, growth=growth)
    if not np.array_equal(columns.lines, active):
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
    if target not in TARGETS:
        raise ExportError(f"target must be one of {TARGETS}, got {target!r}")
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

    g = _Graph()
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
        "format_version": _FORMAT_VERSION,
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
    return g.model("defectfix_sart", [_tensor("panel", (H, W, C)), _tensor("target", target_shape)],
                   [_tensor("next_panel", (H, W, C))], opset=opset, doc=doc, metadata=info)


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
    g = _Graph()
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
        "format_version": _FORMAT_VERSION,
        "model": "projection",
        "opset": opset,
        "panel_shape": json.dumps([H, W, C]),
        "retina_shape": json.dumps([M_y, M_x]),
        "projection_nnz": int(csr.nnz),
        "projection_sha256": _matrix_sha256(csr),
        **(metadata or {}),
    }
    return g.model("defectfix_projection", [_tensor("panel", (H, W, C))],
                   [_tensor("retina", (M_y, M_x, C))], opset=opset,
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


# --------------------------------------------------------------------------------------------
# From a geometry and a defect map
# --------------------------------------------------------------------------------------------


@dataclass
class ExportResult:
    """What :func:`export_sart` wrote.

    Attributes
    ----------
    files : list of Path
        ``sart.onnx`` (+ its ``.data``), and ``project.onnx`` (+ ``.data``) when requested.
    metadata : dict
        The ``defectfix.*`` entries common to both models (without the prefix).
    projection : Projection
        The P that was exported.
    """

    files: list
    metadata: dict
    projection: object


def export_sart(geometry, defects, path, *, iterations: int = 1, pupil_offset_mm=(0.0, 0.0),
                pupil_diameter_mm: float | None = None, pupil_samples: int = 64,
                accommodation_mm: float | None = None, relaxation: float = 1.0,
                weights: str = "full", target: str = "retina", opset: int = DEFAULT_OPSET,
                projection=None, projection_path=None,
                external_data_threshold_bytes: int = EXTERNAL_DATA_THRESHOLD_BYTES) -> ExportResult:
    """Export the SART step of one panel (geometry + defect map + pupil) to ONNX.

    Parameters
    ----------
    geometry : DisplayGeometry
    defects : DefectMap
        Must match the panel size.
    path : path
        The SART model (``sart.onnx``).
    iterations, relaxation, weights, target, opset :
        See :func:`sart_model`.
    pupil_offset_mm, pupil_diameter_mm, pupil_samples, accommodation_mm :
        The pupil P is built for (:func:`defectfix.projection.build_projection`).
    projection : Projection, optional
        A prebuilt P for this geometry and pupil (the pupil arguments are then ignored).
    projection_path : path, optional
        Also write the retinal-image model ``r = P m`` there (:func:`projection_model`).
    external_data_threshold_bytes : int
        See :func:`save_model`.

    Returns
    -------
    ExportResult

    Raises
    ------
    DefectMapError
        If the map does not fit the panel.
    """
    from .errors import DefectMapError
    from .pipeline import lit_region
    from .projection import build_projection

    if (defects.width, defects.height) != (geometry.display_width_px, geometry.display_height_px):
        raise DefectMapError(
            f"defect map is for a {defects.width} x {defects.height} panel but the geometry's "
            f"display is {geometry.display_width_px} x {geometry.display_height_px}"
        )
    if projection is None:
        projection = build_projection(geometry, pupil_offset_mm=pupil_offset_mm,
                                      pupil_diameter_mm=pupil_diameter_mm,
                                      pupil_samples=pupil_samples, accommodation_mm=accommodation_mm)
    sampling = projection.sampling
    box = lit_region(projection)
    mask, values = defects.fixed_mask, defects.fixed_values
    common = {
        "geometry_sha256": geometry_sha256(geometry),
        "defects_sha256": defects_sha256(mask, values),
        "geometry": json.dumps(geometry.to_dict(), sort_keys=True),
        "pupil_offset_mm": json.dumps(list(sampling.pupil_offset_mm)),
        "pupil_diameter_mm": sampling.pupil_diameter_mm,
        "pupil_samples": sampling.pupil_samples,
        "focus_distance_mm": sampling.focus_distance_mm,
        "lit_region": json.dumps([[int(box[0].start or 0), int(box[0].stop or sampling.shape[0])],
                                  [int(box[1].start or 0), int(box[1].stop or sampling.shape[1])]]),
    }
    panel_shape, retina_shape = projection.panel_shape, projection.retina_shape
    model = sart_model(projection.matrix, panel_shape=panel_shape, retina_shape=retina_shape,
                       fixed_mask=mask, fixed_values=values, iterations=iterations,
                       relaxation=relaxation, weights=weights, target=target, opset=opset,
                       metadata=common)
    files = save_model(model, path, external_data_threshold_bytes=external_data_threshold_bytes)
    if projection_path is not None:
        files += save_model(projection_model(projection.matrix, panel_shape=panel_shape,
                                             retina_shape=retina_shape, opset=opset, metadata=common),
                            projection_path,
                            external_data_threshold_bytes=external_data_threshold_bytes)
    return ExportResult(files, common, projection)


_BUNDLE_README = """\
# defectfix runtime bundle

Everything a headset runtime needs to show defect-corrected frames on this panel:
{width} x {height} pixels, geometry `{geometry_name}` (sha256 `{geometry_sha}`), defect map
sha256 `{defects_sha}` ({fixed} fixed sub-pixels), pupil at ({pupil_x}, {pupil_y}) mm,
{pupil_d} mm wide. Made by defectfix {version}.

| file | what it is |
|---|---|
| `sart.onnx`{sart_data} | {iterations} SART iteration(s) (eq. S.5, S.6) with P, P^T, the weights and the defect mask inside |
| `project.onnx`{project_data} | the retinal image `r = P m` (eq. S.3), to measure what the eye sees |
| `shaders/fullscreen.vert` | vertex shader: one triangle over the viewport, no vertex buffer (draw 3 vertices) |
| `shaders/resample.frag` | resampling (eq. S.1): view texture -> panel image |
| `shaders/antialias.frag` | one pass of the separable eq. S.2 box prefilter; draw it twice (u, then v) |
| `shaders/resample_box2d.frag` | single pass: resampling with a non-separable 2D box (the seed's Appendix C) |
| `uniforms.json` | every uniform's value, GLSL type and unit, the models' inputs and outputs |
| `geometry.toml`, `defects.json` | the geometry and the defect map this bundle was made for |

## Per frame

1. Upload the view (H_v x W_v RGB, row 0 at the top) as a texture with `GL_LINEAR` filtering and
   `GL_CLAMP_TO_EDGE`. Texel row 0 holds image row 0: no flip.
2. Anti-aliasing (optional, eq. S.2): draw `antialias.frag` into an RGBA32F texture of the
   view's size with `antialiasDirection = 0`, `antialiasLength = antialiasLength.x` and
   `antialiasSamples = max(2, ceil(antialiasLength.x * W_v) + 1)`; then from that texture into a
   second one with direction 1 and the `.y` values (`H_v`).
3. Resample: draw `resample.frag` (3 vertices) into a {width} x {height} RGBA32F target, the
   view (or the prefiltered view) bound to `viewTexture`, the `resample` uniforms of
   `uniforms.json` set. Framebuffer row 0 is panel row 0 (the top); set `flipY = true` to draw
   straight into a bottom-up window instead. The result is the panel image m0.
4. Correct: run `sart.onnx` with `panel` = the start (below; m0 for the first frame) and
   `target` = m0 of this frame (the graph forms the retinal target P m0 itself); `next_panel`
   is the corrected panel m_hat to show. The model clamps to [0, 1] and puts the defective
   sub-pixels' stuck values in place itself.
5. Warm start: keep the correction `m_hat - m0` and start the next frame from its own m0 plus
   it (`defectfix runtime --warm-start shift`, the default): the defects are fixed, so the
   correction carries over and keeps converging while the content moves. Feeding `m_hat` back
   as it is (`--warm-start previous`) suits a still image only.

`defectfix runtime . --frames VIDEO_OR_IMAGES` runs exactly this loop (moderngl on a headless
EGL context + onnxruntime; no torch) and reports the time and the retinal PSNR of every frame.

The models are valid only for this geometry, defect map and pupil: their metadata
(`defectfix.geometry_sha256`, `defectfix.defects_sha256`, `defectfix.opset`, ...) says which,
and the runtime refuses a bundle whose files disagree.
"""


def write_bundle(geometry, defects, out_dir, *, iterations: int = 5, pupil_offset_mm=(0.0, 0.0),
                 pupil_diameter_mm: float | None = None, pupil_samples: int = 64,
                 relaxation: float = 1.0, weights: str = "full", opset: int = DEFAULT_OPSET,
                 projection=None,
                 external_data_threshold_bytes: int = EXTERNAL_DATA_THRESHOLD_BYTES) -> dict:
    """Write a runtime bundle: models, shaders, uniforms.json, README, geometry and defect map.

    The SART model takes a panel as its target (``target='panel'``): the runtime passes the
    resampled frame m0 and the graph forms ``P m0`` itself.

    Returns
    -------
    dict
        name -> Path of every file written.
    """
    from . import __version__
    from .gl import SHADER_FILES, shader_source, shader_uniforms

    out = Path(out_dir)
    (out / "shaders").mkdir(parents=True, exist_ok=True)
    result = export_sart(geometry, defects, out / "sart.onnx", iterations=iterations,
                         pupil_offset_mm=pupil_offset_mm, pupil_diameter_mm=pupil_diameter_mm,
                         pupil_samples=pupil_samples, relaxation=relaxation, weights=weights,
                         target="panel", opset=opset, projection=projection,
                         projection_path=out / "project.onnx",
                         external_data_threshold_bytes=external_data_threshold_bytes)
    paths = {p.name: p for p in result.files}
    for file_name in sorted({f for files in SHADER_FILES.values() for f in files}):
        target_path = out / "shaders" / file_name
        target_path.write_text(shader_source(file_name), encoding="utf-8")
        paths[f"shaders/{file_name}"] = target_path
    projection = result.projection
    H, W = projection.panel_shape
    meta = result.metadata
    uniforms = {
        "format": "defectfix-runtime-bundle",
        "format_version": int(_FORMAT_VERSION),
        "defectfix_version": __version__,
        "geometry_sha256": meta["geometry_sha256"],
        "defects_sha256": meta["defects_sha256"],
        "panel": {"width_px": W, "height_px": H, "channels": 3},
        "retina": {"shape": list(projection.retina_shape), "lit_region": json.loads(meta["lit_region"])},
        "pupil": {"offset_mm": json.loads(meta["pupil_offset_mm"]),
                  "diameter_mm": meta["pupil_diameter_mm"], "samples": meta["pupil_samples"]},
        "shaders": {role: {"vertex": f"shaders/{v}", "fragment": f"shaders/{f}"}
                    for role, (v, f) in SHADER_FILES.items()},
        "uniforms": shader_uniforms(geometry),
        "models": {
            "sart": {"file": "sart.onnx", "iterations": int(iterations), "relaxation": relaxation,
                     "weights": weights, "opset": opset,
                     "inputs": {"panel": [H, W, 3], "target": [H, W, 3]},
                     "outputs": {"next_panel": [H, W, 3]},
                     "target": "panel: the resampled frame m0; the target is P m0"},
            "project": {"file": "project.onnx", "inputs": {"panel": [H, W, 3]},
                        "outputs": {"retina": [*projection.retina_shape, 3]}},
        },
    }
    paths["uniforms.json"] = out / "uniforms.json"
    paths["uniforms.json"].write_text(json.dumps(uniforms, indent=2) + "\n", encoding="utf-8")
    paths["geometry.toml"] = out / "geometry.toml"
    geometry.to_file(paths["geometry.toml"])
    paths["defects.json"] = out / "defects.json"
    defects.write(paths["defects.json"])
    offset = json.loads(meta["pupil_offset_mm"])
    readme = _BUNDLE_README.format(
        width=W, height=H, geometry_name=geometry.name, geometry_sha=meta["geometry_sha256"][:16],
        defects_sha=meta["defects_sha256"][:16], fixed=int(defects.fixed_mask.sum()),
        pupil_x=offset[0], pupil_y=offset[1], pupil_d=meta["pupil_diameter_mm"], version=__version__,
        iterations=iterations,
        sart_data=" (+ `sart.onnx.data`)" if (out / "sart.onnx.data").exists() else "",
        project_data=" (+ `project.onnx.data`)" if (out / "project.onnx.data").exists() else "",
    )
    paths["README.md"] = out / "README.md"
    paths["README.md"].write_text(readme, encoding="utf-8")
    return paths
