"""``compile_correction``: C_K of a panel by probing many defects at once.

Derivation (solvers/sart.py's iteration, without clamping, from the defective panel
``x_0 = m0 + S e``, ``S`` scattering the L defect errors ``e = d - D m0`` to their sub-pixels)::

    x_{k+1} = F (x_k - lambda V P^T W (P x_k - r)) + S d,      r = P m0

with ``F`` zeroing the fixed sub-pixels, ``V = diag(v)`` and ``W = diag(w)`` eq. S.6's weights.
Since ``P x_k - r = P (x_k - m0)``, the difference ``y_k = x_k - m0`` obeys

    y_0 = S e,      y_{k+1} = F G y_k + S e,      G = I - lambda V P^T W P

which is linear in ``e``: ``y_K = C_K e``. Column j of ``C_K`` is ``y_K`` for ``e`` the j-th unit
vector, so probing with a 0/1 vector over a set of defects gives the sum of their columns; it
separates into the columns when their supports never meet (:mod:`.colouring`). Channels are
independent (P acts on each), so every probe runs all three channels side by side.

Windowing: the exact column of a defect reaches, in principle, every pixel within K hops of
the P^T P graph. Each defect's iteration is confined to its window ``W_j`` instead (entries
leaving it are dropped after every step), which is what lets many defects share a probe. What is
dropped is bounded (see :func:`compile_correction`, Notes).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import scipy.sparse as sp

from ..errors import DefectMapError
from .colouring import dilated_cells, greedy_colouring, pixel_footprints, pixel_owners, row_cells
from .correction import CompiledCorrection, CompiledCorrectionError, operator_fingerprint
from .firmware import pupil_digest
from .kernel import ProbeProducts

__all__ = ["compile_correction", "check_options", "DEFAULT_RADIUS", "DEFAULT_TOLERANCE"]

log = logging.getLogger(__name__)

#: Default window radius in retinal samples (measured on the prototype: docs/compiled.md).
DEFAULT_RADIUS = 8
#: Default drop threshold of an entry of C_K (per unit of defect error).
DEFAULT_TOLERANCE = 1e-4


def _resolve_operator(projection_or_matrix, retina_shape):
    """(matrix, panel_shape or None, retinal grid shape) of a projection or a bare matrix."""
    source = projection_or_matrix
    if hasattr(source, "matrix") and hasattr(source, "panel_shape"):
        matrix = source.matrix
        panel_shape = tuple(int(v) for v in source.panel_shape)
        grid = tuple(int(v) for v in source.retina_shape)
        if retina_shape is not None and tuple(int(v) for v in retina_shape) != grid:
            raise CompiledCorrectionError(
                f"retina_shape {tuple(retina_shape)} disagrees with the projection's {grid}")
    elif sp.issparse(source):
        matrix = source
        panel_shape = None
        grid = (int(source.shape[0]), 1) if retina_shape is None else tuple(int(v) for v in retina_shape)
    else:
        raise CompiledCorrectionError(
            "compile_correction needs a Projection, EyeboxProjection or scipy sparse matrix, got "
            f"{type(source).__name__}")
    if matrix.ndim != 2:
        raise CompiledCorrectionError(f"P must be 2-D, got shape {matrix.shape}")
    if len(grid) != 2 or min(grid) < 1 or matrix.shape[0] % (grid[0] * grid[1]):
        raise CompiledCorrectionError(
            f"P has {matrix.shape[0]} rows, not a multiple of the retinal grid {grid}")
    data = sp.csr_array(matrix).data
    if data.size and not (np.all(np.isfinite(data)) and data.min() >= 0):
        raise CompiledCorrectionError("P must have finite nonnegative entries (a projection's are)")
    return matrix, panel_shape, grid


def _defect_arrays(defects, panel_shape, n_columns):
    """(fixed_mask (H, W, 3) bool, fixed_values (H, W, 3) float64) of a DefectMap or a pair."""
    if hasattr(defects, "fixed_mask") and hasattr(defects, "fixed_values"):
        mask, values = defects.fixed_mask, defects.fixed_values
    elif isinstance(defects, (tuple, list)) and len(defects) == 2:
        mask, values = defects
    else:
        raise DefectMapError(
            f"defects must be a DefectMap or a (fixed_mask, fixed_values) pair, got {type(defects).__name__}")
    mask = np.asarray(mask)
    values = np.asarray(values, dtype=np.float64)
    if mask.ndim != 3 or mask.shape[2] != 3:
        raise DefectMapError(f"fixed_mask must have shape (H, W, 3), got {mask.shape}")
    if values.shape != mask.shape:
        raise DefectMapError(f"fixed_values must have the mask's shape {mask.shape}, got {values.shape}")
    if mask.dtype != np.bool_:
        if not np.all((mask == 0) | (mask == 1)):
            raise DefectMapError("fixed_mask must be boolean (or 0/1)")
        mask = mask.astype(bool)
    H, W = mask.shape[:2]
    if panel_shape is not None and (H, W) != tuple(panel_shape):
        raise DefectMapError(
            f"defect map is for a {W} x {H} panel but P is for a {panel_shape[1]} x {panel_shape[0]} panel")
    if H * W != n_columns:
        raise DefectMapError(f"defect map is for a {W} x {H} panel ({H * W} pixels) but P has {n_columns} columns")
    stuck = values[mask]
    if not (np.all(np.isfinite(stuck)) and np.all((stuck >= 0) & (stuck <= 1))):
        raise DefectMapError("fixed values must lie in [0, 1]")
    return mask, values


def check_options(*, hops: int = 30, tolerance: float = DEFAULT_TOLERANCE, relaxation: float = 1.0,
                  weights: str = "full", radius: int | None = DEFAULT_RADIUS, batch: int = 4) -> tuple:
    """Validate :func:`compile_correction`'s options (before any P is built).

    Returns
    -------
    tuple
        ``(hops, tolerance, relaxation, radius, batch)`` as int / float.

    Raises
    ------
    CompiledCorrectionError
        The first bad option, named, with the value given.
    """
    return _check_options(hops, tolerance, relaxation, weights, radius, batch)


def _check_options(hops, tolerance, relaxation, weights, radius, batch):
    if isinstance(hops, bool) or not isinstance(hops, (int, np.integer)) or hops < 0:
        raise CompiledCorrectionError(f"hops must be an integer >= 0, got {hops!r}")
    try:
        tolerance = float(tolerance)
    except (TypeError, ValueError):
        raise CompiledCorrectionError(f"tolerance must be a number, got {tolerance!r}") from None
    if not (tolerance >= 0 and math.isfinite(tolerance)):
        raise CompiledCorrectionError(f"tolerance must be finite and >= 0, got {tolerance!r}")
    try:
        relaxation = float(relaxation)
    except (TypeError, ValueError):
        raise CompiledCorrectionError(f"relaxation must be a number, got {relaxation!r}") from None
    if not 0.0 < relaxation < 2.0:
        raise CompiledCorrectionError(f"relaxation must lie in (0, 2), got {relaxation!r}")
    if weights not in ("full", "free"):
        raise CompiledCorrectionError(f"weights must be 'full' or 'free', got {weights!r}")
    if radius is not None and (isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius < 0):
        raise CompiledCorrectionError(f"radius must be None or an integer >= 0, got {radius!r}")
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise CompiledCorrectionError(f"batch must be an integer >= 1, got {batch!r}")
    return int(hops), tolerance, relaxation, None if radius is None else int(radius), int(batch)


def compile_correction(projection_or_matrix, defects, *, hops: int = 30,
                       tolerance: float = DEFAULT_TOLERANCE, relaxation: float = 1.0,
                       weights: str = "full", radius: int | None = DEFAULT_RADIUS,
                       retina_shape=None, batch: int = 4, probe_together: bool = True,
                       progress=None) -> CompiledCorrection:
    """Compile K = ``hops`` unclamped SART iterations of one panel into a sparse matrix C_K.

    Parameters
    ----------
    projection_or_matrix : Projection, EyeboxProjection or scipy sparse matrix, shape (M, H*W)
        P, for one pupil or stacked over an eye box (``defectfix.pupils.projection_for``).
    defects : DefectMap or (fixed_mask, fixed_values)
        The panel's defects, arrays of shape (H, W, 3).
    hops : int, optional
        K, the SART iterations compiled (default 30).
    tolerance : float, optional
        Entries of C_K with ``|c| < tolerance`` are dropped (default 1e-4; 0 keeps every
        nonzero). An entry is the change of a sub-pixel per unit of defect error.
    relaxation : float, optional
        SART's ``lambda`` in (0, 2) (default 1).
    weights : {'full', 'free'}, optional
        SART's row weights (see :class:`solvers.SART`).
    radius : int or None, optional
        Window radius in retinal samples (default 8): each defect's iteration is confined to
        the pixels whose whole footprint lies within ``radius`` samples of the defect's own.
        ``None``: no window, the exact C_K (every defect probed alone: slow on a full panel).
    retina_shape : (int, int), optional
        The grid of retinal directions of a bare matrix (rows of P in C order, repeated per
        pupil block); default (M, 1). Taken from a projection otherwise.
    batch : int, optional
        Colours probed per pass (each pass runs 3 x ``batch`` probe columns; default 4).
    probe_together : bool, optional
        Probe every colour class at once (default True). False probes each defect alone (same
        result; for testing the colouring).
    progress : callable(done, total), optional
        Called after each pass.

    Returns
    -------
    CompiledCorrection
        With ``info``: colours per channel, probe columns, passes, seconds, the largest and
        summed column bounds.

    Raises
    ------
    DefectMapError
        For a defect map of another panel size or malformed masks/values.
    CompiledCorrectionError
        For a bad option or something other than a projection or sparse matrix.

    Notes
    -----
    ``C_K e = y_K`` with ``y_0 = S e``, ``y_{k+1} = F G y_k + S e``, ``G = I - lambda V P^T W P``
    (module docstring). In the norm ``||x||_V^2 = sum_n x_n^2 / v_n`` SART's ``F G F`` is
    non-expansive: ``W^{1/2} P V^{1/2}`` has spectral norm at most 1 (Schur test with the row
    and column sums of P), so ``V P^T W P`` has eigenvalues in [0, 1] and ``G``'s lie in
    ``[1 - lambda, 1]``. The windowed iterate ``z`` of defect j drops
    ``l_k = (I - M_j) F G z_k`` at step k, and the exact column differs from the windowed one
    by at most ``sum_k ||l_k||_V``. With B the rows of P that touch a dropped pixel,
    ``||l_k||_V <= lambda ||W^{1/2} (P z_k)|_B||``, which the probe evaluates per defect at
    every step. Entries dropped by ``tolerance`` add their own ``||.||_V``. The sum is
    ``column_bounds[j]``, and for any frame
    ``||apply(m0, clip=False) - m_K||_V <= sum_j |e_j| column_bounds[j]``.
    """
    start_time = time.perf_counter()
    hops, tolerance, relaxation, radius, batch = _check_options(hops, tolerance, relaxation, weights,
                                                                radius, batch)
    matrix, panel_shape, grid = _resolve_operator(projection_or_matrix, retina_shape)
    M, N = (int(s) for s in matrix.shape)
    mask, values = _defect_arrays(defects, panel_shape, N)
    H, W = mask.shape[:2]
    mask_flat = mask.reshape(N, 3)

    import solvers

    # SART's own weights (eq. S.6), so compiled and iterated SART cannot drift apart.
    weight_operator = solvers.SparseOperator(matrix, dtype=np.float64)
    w, v = solvers.sart_weights(weight_operator, dtype=np.float64,
                                free_mask=~mask_flat if weights == "free" else None)
    w_rows = np.broadcast_to(np.asarray(w, dtype=np.float64), (M, 3))
    v = np.asarray(v, dtype=np.float64).reshape(N)
    columns = np.flatnonzero(v > 0)  # the pixels SART can move
    products = ProbeProducts(matrix, columns, dtype=np.float64)
    n = columns.size
    active_of = np.full(N, -1, dtype=np.int64)
    active_of[columns] = np.arange(n)
    step_column = (relaxation * v[columns])[:, None]
    weight_norm = 1.0 / v[columns]  # ||x||_V^2 = sum x^2 / v
    free_active = ~mask_flat[columns]

    cells_of_rows = row_cells(M, grid)
    n_cells = grid[0] * grid[1]
    pixel_cells, footprint_starts = pixel_footprints(products.adjoint_matrix, cells_of_rows, n_cells)
    segment_starts = footprint_starts[:-1]

    defect_index = np.flatnonzero(mask.reshape(-1))
    L = defect_index.size
    defect_values = values.reshape(-1)[defect_index].astype(np.float32)
    leak_bound = np.zeros(L)

    # Per channel: the defects (column of C, active pixel) that move anything, and their windows.
    window_cells: dict[int, np.ndarray] = {}
    per_channel = []
    for c in range(3):
        cols = np.flatnonzero(defect_index % 3 == c)
        pixels = active_of[defect_index[cols] // 3]
        seen = pixels >= 0
        cols, pixels = cols[seen], pixels[seen]
        for p in np.unique(pixels).tolist():
            if p not in window_cells:
                footprint = pixel_cells[footprint_starts[p]:footprint_starts[p + 1]]
                window_cells[p] = dilated_cells(footprint, grid, radius)
        if probe_together and radius is not None:
            colours = greedy_colouring([window_cells[p] for p in pixels.tolist()], n_cells)
        else:
            colours = np.arange(cols.size, dtype=np.int64)
        per_channel.append((cols, pixels, colours))
    n_colours = [int(col.max()) + 1 if col.size else 0 for _, _, col in per_channel]
    slots = max(n_colours, default=0)
    passes = math.ceil(slots / batch) if hops else 0

    triplet_rows, triplet_cols, triplet_vals = [], [], []
    for pass_index in range(passes):
        slot_ids = range(pass_index * batch, min(slots, (pass_index + 1) * batch))
        probes = []  # (channel, defect columns, active pixels, owner per pixel, row labels)
        for slot in slot_ids:
            for c, (cols, pixels, colours) in enumerate(per_channel):
                chosen = np.flatnonzero(colours == slot)
                labels = np.full(n_cells, -1, dtype=np.int64)
                for local, p in enumerate(pixels[chosen].tolist()):
                    labels[window_cells[p]] = local
                owner = pixel_owners(labels, pixel_cells, segment_starts)
                probes.append((c, cols[chosen], pixels[chosen], owner, labels[cells_of_rows]))
        Q = len(probes)
        channel = np.array([p[0] for p in probes])
        window = np.empty((n, Q), dtype=bool)
        for q, (c, _, _, owner, _) in enumerate(probes):
            np.logical_and(owner >= 0, free_active[:, c], out=window[:, q])
        dropped = free_active[:, channel] & ~window
        touches_dropped = products.forward(dropped.astype(np.float64)) > 0
        row_weight = np.ascontiguousarray(w_rows[:, channel])
        window_values = window.astype(np.float64)
        y = np.zeros((n, Q))
        seed_rows = np.concatenate([p[2] for p in probes]).astype(np.int64)
        seed_cols = np.concatenate([np.full(p[2].size, q) for q, p in enumerate(probes)]).astype(np.int64)
        y[seed_rows, seed_cols] = 1.0
        # The leak bound's terms: rows touching a dropped pixel, binned by the defect whose
        # window they lie in (bins of all probes side by side, one bincount per step).
        bin_offset = np.cumsum([0] + [p[1].size for p in probes])
        labelled = np.stack([p[4] for p in probes], axis=1)
        boundary = np.flatnonzero((touches_dropped & (labelled >= 0)).ravel())
        boundary_bins = (labelled + bin_offset[:-1]).ravel()[boundary]
        boundary_weights = row_weight.ravel()[boundary]
        bin_columns = np.concatenate([p[1] for p in probes])
        del labelled, touches_dropped, dropped
        for _ in range(hops):
            retinal = products.forward(y)
            if boundary.size:
                squares = np.bincount(boundary_bins, minlength=bin_offset[-1],
                                      weights=boundary_weights * retinal.ravel()[boundary] ** 2)
                leak_bound[bin_columns] += relaxation * np.sqrt(squares)
            retinal *= row_weight
            change = products.adjoint(retinal)
            change *= step_column
            y -= change
            y *= window_values
            y[seed_rows, seed_cols] = 1.0
        for q, (c, cols, _, owner, _) in enumerate(probes):
            hit = np.flatnonzero(window[:, q] & (y[:, q] != 0))
            triplet_rows.append(columns[hit] * 3 + c)
            triplet_cols.append(cols[owner[hit]])
            triplet_vals.append(y[hit, q])
        if progress is not None:
            progress(pass_index + 1, passes)

    rows_all = np.concatenate(triplet_rows) if triplet_rows else np.zeros(0, dtype=np.int64)
    cols_all = np.concatenate(triplet_cols) if triplet_cols else np.zeros(0, dtype=np.int64)
    vals_all = np.concatenate(triplet_vals) if triplet_vals else np.zeros(0)
    keep = np.abs(vals_all) >= tolerance if tolerance > 0 else vals_all != 0
    drop = ~keep
    dropped_sq = np.bincount(cols_all[drop], minlength=L,
                             weights=vals_all[drop] ** 2 * weight_norm[active_of[rows_all[drop] // 3]])
    column_bounds = leak_bound + np.sqrt(dropped_sq)
    rows_all, cols_all, vals_all = rows_all[keep], cols_all[keep], vals_all[keep]
    affected = np.unique(rows_all)
    compiled = sp.csr_array(
        sp.coo_array((vals_all.astype(np.float32), (np.searchsorted(affected, rows_all), cols_all)),
                     shape=(affected.size, L)))
    compiled.sum_duplicates()
    seconds = time.perf_counter() - start_time
    info = {
        "colours_per_channel": n_colours, "passes": passes,
        "probe_columns": int(passes and sum(min(batch, slots - i * batch) for i in range(passes)) * 3),
        "active_pixels": int(n), "compile_seconds": seconds,
        "max_column_bound": float(column_bounds.max(initial=0.0)),
        "sum_column_bound": float(column_bounds.sum()),
        "p_nnz": int(sp.csr_array(matrix).nnz),
        "p_bytes": int(_csr_bytes(matrix)),
        "pupils_sha256": pupil_digest(projection_or_matrix),  # None for a bare matrix
    }
    log.info("compiled C_%d for %d defective sub-pixels: %d colours, %d passes, %d entries "
             "(%.1f MB), %.2f s", hops, L, slots, passes, compiled.nnz, _csr_bytes(compiled) / 1e6, seconds)
    return CompiledCorrection(
        panel_shape=(H, W), defect_index=defect_index.astype(np.int64), defect_values=defect_values,
        rows=affected.astype(np.int64), matrix=compiled, column_bounds=column_bounds, hops=hops,
        relaxation=relaxation, weights=weights, tolerance=tolerance, radius=radius,
        operator_shape=(M, N), operator_fingerprint=operator_fingerprint(matrix), info=info,
        source=projection_or_matrix,
    )


def _csr_bytes(matrix) -> int:
    csr = sp.csr_array(matrix)
    return csr.data.nbytes + csr.indices.nbytes + csr.indptr.nbytes
