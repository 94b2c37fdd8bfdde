"""The compiled correction of one panel: apply it to a frame, bound its error, save and load it."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..errors import CompiledCorrectionError
from . import firmware
from .kernel import CorrectionKernel

__all__ = ["CompiledCorrection", "CompiledCorrectionError", "FORMAT", "FORMAT_VERSION",
           "operator_fingerprint", "clipped_sart"]

log = logging.getLogger(__name__)

#: Name stored in every compiled-correction file.
FORMAT = "defectfix-compiled-correction"
#: Version of the file layout this module writes (and the newest it reads).
FORMAT_VERSION = 1

_ARRAYS = ("defect_index", "defect_values", "rows", "indptr", "indices", "data", "column_bounds")


def operator_fingerprint(matrix) -> str:
    """A digest of P's shape, structure and values (BLAKE2b, 32 hex digits).

    It tells whether the warm SART iterations after a compiled step run on the P the operator
    was compiled for; a different P (another geometry, pupil set or retinal sampling) would give
    iterations that do not continue the compiled ones.
    """
    csr = sp.csr_array(matrix)
    digest = hashlib.blake2b(digest_size=16)
    digest.update(repr(tuple(int(s) for s in csr.shape)).encode())
    for array, dtype in ((csr.indptr, np.int64), (csr.indices, np.int64), (csr.data, np.float32)):
        digest.update(np.ascontiguousarray(array, dtype=dtype).tobytes())
    return digest.hexdigest()


def clipped_sart(operator, matrix, m0, start, fixed_mask, fixed_values, *, iterations: int,
                 relaxation: float = 1.0, weights: str = "full") -> np.ndarray:
    """``iterations`` SART iterations (fixing and clamping, eq. S.5) from ``start`` towards P m0.

    The per-frame loop of the runtime, without the end-of-run objective and KKT evaluation of
    :meth:`solvers.SART.run`: one product with P for the start, then one with P^T and one with P
    per iteration. Used after a compiled step and, from the defective panel, as the SART
    baseline of the benchmark, so both are timed the same way.

    Parameters
    ----------
    operator : solvers operator
        ``P`` wrapped for the solvers (e.g. :func:`defectfix.pipeline.solver_operator`).
    matrix : scipy sparse array, shape (M, N)
        The same P, for the target ``r = P m0``.
    m0 : ndarray, shape (H, W, 3)
        The frame (defect-free panel image).
    start : ndarray, shape (H, W, 3)
        Where to start (the compiled panel, or the defective panel).
    fixed_mask, fixed_values : ndarray, shape (H, W, 3)
    iterations : int
    relaxation : float
    weights : {'full', 'free'}

    Returns
    -------
    ndarray, shape (H, W, 3), float32
    """
    import solvers

    H, W = m0.shape[:2]
    N = H * W
    target = np.asarray(matrix @ np.asarray(m0, dtype=np.float32).reshape(N, 3))
    problem = solvers.Problem(operator, target, fixed_mask.reshape(N, 3), fixed_values.reshape(N, 3))
    sart = solvers.SART(max_iter=iterations, tol=0.0, relaxation=relaxation, weights=weights,
                        record_objective=False)
    state = sart.init_state(problem, np.asarray(start, dtype=np.float32).reshape(N, 3))
    x = state.x
    for _ in range(iterations):
        x, state = sart.update(x, state, problem)
    return np.asarray(x, dtype=np.float32).reshape(H, W, 3)


def _solver_operator(source):
    """The solvers operator of a Projection / EyeboxProjection (cached by the pipeline) or matrix."""
    if hasattr(source, "matrix") and hasattr(source, "panel_shape"):
        from ..pipeline import solver_operator

        return solver_operator(source), source.matrix
    from solvers.kernels import fast_operator

    return fast_operator(source), source


@dataclass(frozen=True, eq=False)
class CompiledCorrection:
    """``C_K``: K unclipped SART iterations of one panel as one sparse matrix (eq. S.5, S.6).

    With the panel target ``r = P m0`` and a start at the defective panel, K SART iterations
    *without clamping* give ``m_K = m0 + C_K e`` with ``e = d - D m0`` (the defects' stuck
    values minus what the frame wants there), and ``C_K`` depends on P and the defect positions
    only. :meth:`apply` computes it with one gather and one sparse product, then clamps.

    Attributes
    ----------
    panel_shape : (int, int)
        (H, W) of the panel.
    defect_index : ndarray of int64, shape (L,)
        Flat sub-pixel index ``(y W + x) 3 + c`` of every defective sub-pixel, increasing.
    defect_values : ndarray of float32, shape (L,)
        ``d``, their stuck values.
    rows : ndarray of int64, shape (R,)
        The free sub-pixels ``C_K`` changes (flat index as above), increasing.
    matrix : scipy.sparse.csr_array, shape (R, L), float32
        ``C_K`` restricted to ``rows``.
    column_bounds : ndarray of float64, shape (L,)
        ``beta_j``: how far column j may be from the exact ``C_K`` column, in the norm
        ``||x||_V = sqrt(sum_n colsum_n x_n^2)`` (see :meth:`error_bound`).
    hops, relaxation, weights, tolerance, radius
        The options it was compiled with (see :func:`defectfix.compiled.compile_correction`).
    operator_shape : (int, int)
        Shape of the P it was compiled for.
    operator_fingerprint : str
        :func:`operator_fingerprint` of that P.
    info : dict
        Compile statistics (colours, probes, seconds, ...), saved with it.
    """

    panel_shape: tuple
    defect_index: np.ndarray
    defect_values: np.ndarray
    rows: np.ndarray
    matrix: sp.csr_array
    column_bounds: np.ndarray
    hops: int
    relaxation: float
    weights: str
    tolerance: float
    radius: int | None
    operator_shape: tuple
    operator_fingerprint: str
    info: dict = field(default_factory=dict)
    source: object = field(default=None, repr=False)
    _attached: dict = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ sizes

    @property
    def n_defects(self) -> int:
        """L, defective sub-pixels (columns of ``C_K``)."""
        return int(self.defect_index.size)

    @property
    def nnz(self) -> int:
        """Stored entries of ``C_K``."""
        return int(self.matrix.nnz)

    @property
    def nbytes(self) -> int:
        """Bytes of everything :meth:`apply` needs: ``C_K`` (CSR), its rows, the defects."""
        m = self.matrix
        return int(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes + self.rows.nbytes
                   + self.defect_index.nbytes + self.defect_values.nbytes)

    @property
    def fixed_mask(self) -> np.ndarray:
        """The defect mask it was compiled for, bool (H, W, 3)."""
        H, W = self.panel_shape
        mask = np.zeros(H * W * 3, dtype=bool)
        mask[self.defect_index] = True
        return mask.reshape(H, W, 3)

    @property
    def fixed_values(self) -> np.ndarray:
        """The stuck values (0 elsewhere), float32 (H, W, 3)."""
        H, W = self.panel_shape
        values = np.zeros(H * W * 3, dtype=np.float32)
        values[self.defect_index] = self.defect_values
        return values.reshape(H, W, 3)

    # ------------------------------------------------------------------ applying

    def _check_panel(self, m0) -> np.ndarray:
        H, W = self.panel_shape
        panel = np.asarray(m0)
        if panel.shape != (H, W, 3):
            raise CompiledCorrectionError(
                f"this compiled correction is for a {W} x {H} panel: m0 must have shape "
                f"{(H, W, 3)}, got {panel.shape}")
        if not np.issubdtype(panel.dtype, np.number):
            raise CompiledCorrectionError(f"m0 must be numeric, got dtype {panel.dtype}")
        panel = np.array(panel, dtype=np.float32)  # a copy: the caller's frame is not changed
        if not np.all(np.isfinite(panel)):
            raise CompiledCorrectionError("m0 contains NaN or infinite values")
        return panel

    def defect_error(self, m0) -> np.ndarray:
        """``e = d - D m0``, shape (L,), float32."""
        flat = self._check_panel(m0).reshape(-1)
        return self.defect_values - flat[self.defect_index]

    def apply(self, m0, *, iterations: int = 0, projection=None, clip: bool = True) -> np.ndarray:
        """The corrected panel of frame ``m0``: ``m0 + C_K e``, clamped, defects set, then SART.

        Parameters
        ----------
        m0 : array_like, shape (H, W, 3)
            The frame (what a defect-free panel would show); not modified.
        iterations : int, optional
            Clipped SART iterations after the compiled step (default 0), warm-started from it,
            towards ``P m0`` with the compiled relaxation and weights.
        projection : Projection, EyeboxProjection or sparse matrix, optional
            The P for those iterations; default the one it was compiled with. A loaded operator
            carries no P: pass it here. It must be the P it was compiled for.
        clip : bool, optional
            Clamp the compiled step to [0, 1] (default True). ``clip=False`` returns the exact
            linear map, equal to K unclamped SART iterations (up to the truncation of
            :meth:`error_bound`); the SART iterations after it clamp either way.

        Returns
        -------
        ndarray, shape (H, W, 3), float32

        Raises
        ------
        CompiledCorrectionError
            For a frame of the wrong shape or with non-finite values, a negative ``iterations``,
            or iterations without a P (or with a P it was not compiled for).
        """
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
            raise CompiledCorrectionError(f"iterations must be an integer >= 0, got {iterations!r}")
        panel = self._check_panel(m0)
        flat = panel.reshape(-1)
        error = self.defect_values - flat[self.defect_index]
        flat[self.rows] += self.kernel(error)
        if clip:
            np.clip(flat, 0.0, 1.0, out=flat)
        flat[self.defect_index] = self.defect_values
        if iterations:
            operator, matrix = self._operator_for(projection)
            panel = clipped_sart(operator, matrix, np.asarray(m0, dtype=np.float32), panel,
                                 self.fixed_mask, self.fixed_values, iterations=int(iterations),
                                 relaxation=self.relaxation, weights=self.weights)
        return panel

    @property
    def kernel(self) -> CorrectionKernel:
        """The per-frame product ``C e`` (:class:`~defectfix.compiled.kernel.CorrectionKernel`:
        the native kernel where the solvers have it), made on first use and kept."""
        kernel = self._attached.get("kernel")
        if kernel is None:
            kernel = self._attached["kernel"] = CorrectionKernel(self.matrix)
        return kernel

    def error_bound(self, m0) -> float:
        """Bound on ``||apply(m0, clip=False) - m_K||_V``, ``m_K`` the exact K unclamped iterations.

        ``||x||_V = sqrt(sum_n colsum_n ||x_n||^2)`` weighs each pixel by the light it sends to
        the retina (``colsum_n = 1 / v_n`` of eq. S.6). The bound is ``sum_j |e_j| beta_j``
        (:attr:`column_bounds`); see docs/compiled.md for its derivation. It also bounds the
        retinal error: ``||W^{1/2} P x|| <= ||x||_V``, and ``||P x|| <= ||x||_V`` with the
        'full' weights (every row sum of P is at most 1).
        """
        return float(np.dot(np.abs(self.defect_error(m0)).astype(np.float64), self.column_bounds))

    def _operator_for(self, projection):
        source = self.source if projection is None else projection
        if source is None:
            raise CompiledCorrectionError(
                "SART iterations after the compiled step need P, and a loaded compiled correction "
                "carries none: pass projection= (the P it was compiled for)")
        cached = self._attached.get("entry")
        if cached is not None and cached[0] is source:
            return cached[1], cached[2]
        matrix = source.matrix if hasattr(source, "panel_shape") else source
        if not sp.issparse(matrix):
            raise CompiledCorrectionError(
                f"projection must be a Projection, EyeboxProjection or sparse matrix, got {type(source).__name__}")
        if tuple(matrix.shape) != tuple(self.operator_shape) or operator_fingerprint(matrix) != self.operator_fingerprint:
            raise CompiledCorrectionError(
                f"this correction was compiled for another P (shape {tuple(self.operator_shape)}); "
                f"the given P has shape {tuple(matrix.shape)} and other entries")
        operator, matrix = _solver_operator(source)
        self._attached["entry"] = (source, operator, matrix)
        return operator, matrix

    def truncated(self, tolerance: float, *, projection=None) -> "CompiledCorrection":
        """A copy without the entries below ``tolerance``, its column bounds grown to match.

        The bound of each column grows by the ``||.||_V`` norm of what is dropped (triangle
        inequality), which needs P's column sums: ``projection`` (default the compiled-with P).
        One compile at tolerance 0 then gives the whole size / accuracy trade-off.

        Raises
        ------
        CompiledCorrectionError
            For a negative tolerance, one below the compiled one, or no P.
        """
        try:
            tolerance = float(tolerance)
        except (TypeError, ValueError):
            raise CompiledCorrectionError(f"tolerance must be a number, got {tolerance!r}") from None
        if not (tolerance >= self.tolerance and math.isfinite(tolerance)):
            raise CompiledCorrectionError(
                f"tolerance must be finite and >= the compiled {self.tolerance:g}, got {tolerance!r}")
        source = self.source if projection is None else projection
        if source is None:
            raise CompiledCorrectionError("truncating needs P's column sums: pass projection=")
        matrix = source.matrix if hasattr(source, "panel_shape") else source
        colsum = np.asarray(sp.csr_array(matrix).sum(axis=0, dtype=np.float64)).reshape(-1)
        coo = sp.coo_array(self.matrix)
        drop = np.abs(coo.data) < tolerance
        rows = self.rows[coo.row[drop]]
        extra = np.bincount(coo.col[drop], minlength=self.n_defects,
                            weights=coo.data[drop].astype(np.float64) ** 2 * colsum[rows // 3])
        keep = ~drop
        kept_rows = np.unique(coo.row[keep])
        matrix_kept = sp.csr_array(
            (coo.data[keep], (np.searchsorted(kept_rows, coo.row[keep]), coo.col[keep])),
            shape=(kept_rows.size, self.n_defects))
        bounds = self.column_bounds + np.sqrt(extra)
        info = dict(self.info, truncated_from=self.tolerance,
                    max_column_bound=float(bounds.max(initial=0.0)), sum_column_bound=float(bounds.sum()))
        return replace(self, rows=self.rows[kept_rows], matrix=matrix_kept, column_bounds=bounds,
                       tolerance=tolerance, info=info, source=source, _attached={})

    # ------------------------------------------------------------------ files

    def _metadata(self) -> dict:
        """What a file stores beside the arrays (the options, P's shape and fingerprint, info)."""
        return {
            "panel_shape": [int(v) for v in self.panel_shape],
            "hops": int(self.hops), "relaxation": float(self.relaxation), "weights": self.weights,
            "tolerance": float(self.tolerance), "radius": self.radius,
            "operator_shape": [int(v) for v in self.operator_shape],
            "operator_fingerprint": self.operator_fingerprint,
            "info": self.info,
        }

    def save(self, path, *, format: str = "dfc", bits: int | None = None, block: int | None = None) -> Path:
        """Write the operator to ``path`` atomically.

        Parameters
        ----------
        path : path
        format : {'dfc', 'npz'}
            'dfc' (default): the firmware table of docs/firmware-format.md, values quantized to
            ``bits`` per ``block`` (:mod:`defectfix.compiled.firmware`); its column bounds grow by
            the quantization error when the operator knows its P (else they are inf). 'npz': the
            float32 archive of version 1 (exact, several times larger).
        bits, block : int, optional
            Quantization of 'dfc' (default :data:`~defectfix.compiled.firmware.DEFAULT_BITS` and
            ``DEFAULT_BLOCK``).

        Returns
        -------
        Path

        Raises
        ------
        CompiledCorrectionError
            For an unknown format or bad quantization options.
        """
        path = Path(path)
        options = firmware.check_save_options(format=format, bits=bits, block=block)
        if options["format"] == "dfc":
            blob = firmware.encode(self, bits=options["bits"], block=options["block"], metadata=self._metadata())
            write = lambda fh: fh.write(blob)  # noqa: E731
        else:
            write = self._write_npz
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        with open(tmp, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
        return path

    def _write_npz(self, fh) -> None:
        m = self.matrix
        arrays = {
            "defect_index": self.defect_index.astype(np.int64),
            "defect_values": self.defect_values.astype(np.float32),
            "rows": self.rows.astype(np.int64),
            "indptr": m.indptr.astype(np.int64), "indices": m.indices.astype(np.int32),
            "data": m.data.astype(np.float32),
            "column_bounds": self.column_bounds.astype(np.float64),
        }
        np.savez(fh, format=np.array(FORMAT), version=np.array(FORMAT_VERSION),
                 meta=np.array(json.dumps(self._metadata())), **arrays)

    @classmethod
    def load(cls, path, *, panel_shape=None) -> "CompiledCorrection":
        """Read an operator written by :meth:`save`: a ``.dfc`` table or a version-1 ``.npz``.

        The format is told by the file's first bytes, not its name. A table's values are the
        dequantized ones (float32), its stuck values ``code / 65535``.

        Parameters
        ----------
        path : path
        panel_shape : (int, int), optional
            (H, W) the caller's panel has; a file compiled for another size is refused.

        Raises
        ------
        CompiledCorrectionError
            For a missing, corrupt, truncated or foreign file (a table's checksum, header and
            stream sizes are checked), a newer format version, inconsistent contents, or a panel
            size other than ``panel_shape``.
        """
        path = Path(path)
        if not path.is_file():
            raise CompiledCorrectionError(f"no compiled correction file at {path}")
        try:
            with open(path, "rb") as fh:
                head = fh.read(len(firmware.MAGIC))
        except OSError as exc:
            raise CompiledCorrectionError(f"{path} is not readable: {exc}") from None
        if firmware.is_firmware(head):
            try:
                meta, arrays = firmware.decode(path.read_bytes()).correction_parts()
            except CompiledCorrectionError as exc:
                raise CompiledCorrectionError(f"{path}: {exc}") from None
        else:
            meta, arrays = cls._read_npz(path)
        try:
            correction = cls._from_parts(meta, arrays)
        except CompiledCorrectionError as exc:
            raise CompiledCorrectionError(f"{path}: {exc}") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise CompiledCorrectionError(f"{path} has malformed metadata: {exc!r}") from None
        if panel_shape is not None and tuple(int(v) for v in panel_shape) != correction.panel_shape:
            H, W = correction.panel_shape
            raise CompiledCorrectionError(
                f"{path} was compiled for a {W} x {H} panel, not {int(panel_shape[1])} x {int(panel_shape[0])}")
        return correction

    @staticmethod
    def _read_npz(path: Path) -> tuple[dict, dict]:
        """(meta, arrays) of a version-1 ``.npz`` archive."""
        try:
            with np.load(path, allow_pickle=False) as npz:
                names = set(npz.files)
                missing = sorted({"format", "version", "meta", *_ARRAYS} - names)
                if missing:
                    raise CompiledCorrectionError(
                        f"{path} is not a compiled correction file (missing {', '.join(missing)})")
                fmt = str(npz["format"])
                if fmt != FORMAT:
                    raise CompiledCorrectionError(f"{path} is a {fmt!r} file, not a {FORMAT!r} file")
                version = int(npz["version"])
                if version > FORMAT_VERSION or version < 1:
                    raise CompiledCorrectionError(
                        f"{path} has format version {version}; this defectfix reads versions 1 to "
                        f"{FORMAT_VERSION}")
                meta = json.loads(str(npz["meta"]))
                arrays = {name: npz[name] for name in _ARRAYS}
        except CompiledCorrectionError:
            raise
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, TypeError) as exc:
            raise CompiledCorrectionError(f"{path} is not a readable compiled correction file: {exc}") from None
        return meta, arrays

    @classmethod
    def _from_parts(cls, meta: dict, arrays: dict) -> "CompiledCorrection":
        H, W = (int(v) for v in meta["panel_shape"])
        if H < 1 or W < 1:
            raise CompiledCorrectionError(f"panel shape {(H, W)} is not positive")
        size = H * W * 3
        for name, array in arrays.items():
            if array.ndim != 1:
                raise CompiledCorrectionError(f"array {name!r} must be 1-D, got shape {array.shape}")
            kind = "f" if name in ("defect_values", "data", "column_bounds") else "i"
            if array.dtype.kind != kind:
                raise CompiledCorrectionError(f"array {name!r} has dtype {array.dtype}")
        index, values, rows = arrays["defect_index"], arrays["defect_values"], arrays["rows"]
        indptr, indices, data = arrays["indptr"], arrays["indices"], arrays["data"]
        L, R = index.size, rows.size
        if values.size != L or arrays["column_bounds"].size != L:
            raise CompiledCorrectionError(
                f"{L} defects but {values.size} values and {arrays['column_bounds'].size} bounds")

        def increasing_in_range(a, name):
            if a.size and (a[0] < 0 or a[-1] >= size or np.any(np.diff(a) <= 0)):
                raise CompiledCorrectionError(
                    f"{name} must be increasing sub-pixel indices of the {W} x {H} panel")

        increasing_in_range(index, "defect_index")
        increasing_in_range(rows, "rows")
        if np.intersect1d(index, rows).size:
            raise CompiledCorrectionError("rows of the operator include defective sub-pixels")
        if (indptr.size != R + 1 or indptr[0] != 0 or np.any(np.diff(indptr) < 0)
                or indptr[-1] != indices.size or indices.size != data.size):
            raise CompiledCorrectionError("the operator's CSR arrays are inconsistent")
        if indices.size and (indices.min() < 0 or indices.max() >= L):
            raise CompiledCorrectionError(f"operator column indices leave [0, {L})")
        bounds = arrays["column_bounds"]  # inf: unknown (a table saved from an operator without P)
        if not (np.all(np.isfinite(data)) and np.all((values >= 0) & (values <= 1))
                and np.all(bounds >= 0)):
            raise CompiledCorrectionError("non-finite entries, stuck values outside [0, 1] or negative or NaN bounds")
        matrix = sp.csr_array((data.astype(np.float32), indices.astype(np.int32), indptr.astype(np.int64)),
                              shape=(R, L))
        radius = meta["radius"]
        return cls(
            panel_shape=(H, W), defect_index=index.astype(np.int64),
            defect_values=values.astype(np.float32), rows=rows.astype(np.int64), matrix=matrix,
            column_bounds=arrays["column_bounds"].astype(np.float64), hops=int(meta["hops"]),
            relaxation=float(meta["relaxation"]), weights=str(meta["weights"]),
            tolerance=float(meta["tolerance"]), radius=None if radius is None else int(radius),
            operator_shape=tuple(int(v) for v in meta["operator_shape"]),
            operator_fingerprint=str(meta["operator_fingerprint"]), info=dict(meta.get("info", {})),
        )
