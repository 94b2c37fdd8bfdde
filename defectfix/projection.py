"""Ray-traced, per-pupil projection matrix P: panel pixels -> retinal samples (eq. S.3).

For every retinal sample (a direction from the pupil centre, i.e. a point q on the plane the eye
focuses on at distance d_a) and each of S stratified samples u over the pupil disk, the ray
u -> q is traced to the lens plane, refracted by the thin lens of the cell it crosses
(slope' = slope - (x - x_lens) / f), continued d_l to the display, and 1/S is added to
P[m, pixel]. Rays that leave the display are lost, so row sums lie in [0, 1].
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import time
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .errors import ProjectionError
from .optics import DisplayGeometry
from .texture import as_image, sample_bilinear, screen_to_uv

__all__ = [
    "RetinalSampling",
    "Projection",
    "build_projection",
    "ideal_retina",
    "pupil_samples_unit_disk",
    "default_cache_dir",
]

log = logging.getLogger(__name__)

_CACHE_VERSION = "projection-v1"
_RAYS_PER_CHUNK = 2_000_000


@dataclass(frozen=True)
class RetinalSampling:
    """Where the retina is sampled: a regular grid of directions seen from the pupil centre.

    Attributes
    ----------
    shape : (int, int)
        Retinal image size (rows, columns) = (M_y, M_x); M = M_y * M_x rows of P.
    half_field_tan : (float, float)
        Half-field tangents (x, y) covered by the grid.
    focus_distance_mm : float
        Distance d_a of the plane the eye is accommodated on.
    pupil_offset_mm : (float, float)
        Pupil centre in the eye box (0, 0 is the centre).
    pupil_diameter_mm : float
    pupil_samples : int
        Rays per retinal sample (a square number, stratified over the disk).
    """

    shape: tuple
    half_field_tan: tuple
    focus_distance_mm: float
    pupil_offset_mm: tuple
    pupil_diameter_mm: float
    pupil_samples: int

    def directions_tan(self) -> np.ndarray:
        """Direction tangents (tan x, tan y) of every retinal sample, shape (M_y, M_x, 2)."""
        rows, cols = self.shape
        tx, ty = self.half_field_tan
        x = (2 * (np.arange(cols) + 0.5) / cols - 1) * tx
        y = (1 - 2 * (np.arange(rows) + 0.5) / rows) * ty
        return np.stack(np.meshgrid(x, y), axis=-1)

    def focus_points_mm(self) -> np.ndarray:
        """Points q on the focus plane z = d_a, shape (M, 2)."""
        q = np.asarray(self.pupil_offset_mm) + self.focus_distance_mm * self.directions_tan()
        return q.reshape(-1, 2)


def pupil_samples_unit_disk(count: int) -> np.ndarray:
    """Stratified samples over the unit disk, shape (count, 2).

    Cell centres of an n x n grid (count = n^2) mapped by Shirley and Chiu's concentric map,
    which preserves area, so every sample stands for the same share of the pupil; the pattern is
    symmetric under x -> -x and y -> -y.
    """
    n = math.isqrt(count)
    if count < 1 or n * n != count:
        raise ProjectionError(f"pupil_samples must be a positive square number, got {count}")
    a, b = np.meshgrid(2 * (np.arange(n) + 0.5) / n - 1, 2 * (np.arange(n) + 0.5) / n - 1)
    a, b = a.ravel(), b.ravel()
    wide = np.abs(a) > np.abs(b)
    r = np.where(wide, a, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(wide, (np.pi / 4) * (b / a), np.pi / 2 - (np.pi / 4) * (a / b))
    phi = np.nan_to_num(phi)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)


@dataclass(frozen=True)
class Projection:
    """A projection matrix and the retinal sampling it was built with.

    Attributes
    ----------
    matrix : scipy.sparse.csr_array, shape (M, H*W), float32
    sampling : RetinalSampling
    panel_shape : (int, int)
        (H, W) of the panel.
    build_seconds : float
        Time the trace took (0 when loaded from the cache).
    """

    matrix: sp.csr_array
    sampling: RetinalSampling
    panel_shape: tuple
    build_seconds: float = 0.0
    from_cache: bool = False

    @cached_property
    def operator(self):
        """P wrapped once as a ``solvers.SparseOperator`` so its transpose and SART weights are
        computed once and reused by every solve on this projection."""
        import solvers

        return solvers.SparseOperator(self.matrix)

    @property
    def retina_shape(self) -> tuple:
        return tuple(self.sampling.shape)

    def retina_image(self, panel: np.ndarray) -> np.ndarray:
        """Retinal image r = P m of a panel (H, W, 3), shape (M_y, M_x, 3), float32."""
        H, W = self.panel_shape
        panel = np.asarray(panel, dtype=np.float32)
        if panel.shape != (H, W, 3):
            raise ProjectionError(f"panel must have shape {(H, W, 3)}, got {panel.shape}")
        r = self.matrix @ panel.reshape(H * W, 3)
        return np.asarray(r, dtype=np.float32).reshape(*self.retina_shape, 3)


def default_cache_dir() -> Path:
    """``$DEFECTFIX_CACHE_DIR`` or ``~/.cache/defectfix``."""
    return Path(os.environ.get("DEFECTFIX_CACHE_DIR") or Path.home() / ".cache" / "defectfix")


def _sampling_for(geometry, retina_shape, pupil_offset_mm, pupil_diameter_mm, accommodation_mm,
                  pupil_samples, retina_oversample) -> RetinalSampling:
    if pupil_diameter_mm is None:
        pupil_diameter_mm = geometry.pupil_diameter_mm
    try:
        offset = tuple(float(v) for v in pupil_offset_mm)
        assert len(offset) == 2
    except (TypeError, ValueError, AssertionError):
        raise ProjectionError(f"pupil_offset_mm must be a pair (x, y), got {pupil_offset_mm!r}") from None
    if not pupil_diameter_mm > 0:
        raise ProjectionError(f"pupil_diameter_mm must be positive, got {pupil_diameter_mm}")
    reach = max(abs(v) for v in offset) + 0.5 * pupil_diameter_mm
    if reach > 0.5 * geometry.eye_box_mm + 1e-9:
        raise ProjectionError(
            f"a {pupil_diameter_mm} mm pupil at offset {offset} mm leaves the "
            f"{geometry.eye_box_mm:.2f} mm eye box (|offset| + diameter/2 must be <= "
            f"{0.5 * geometry.eye_box_mm:.2f} mm)"
        )
    focus = geometry.screen_distance if accommodation_mm is None else float(accommodation_mm)
    if not focus > 0 or not math.isfinite(focus):
        raise ProjectionError(f"accommodation_mm must be a positive distance, got {accommodation_mm}")
    if retina_shape is None:
        if not retina_oversample > 0:
            raise ProjectionError(f"retina_oversample must be positive, got {retina_oversample}")
        res_x, res_y = geometry.perceived_resolution
        retina_shape = (round(retina_oversample * res_y), round(retina_oversample * res_x))
    try:
        rows, cols = (int(v) for v in retina_shape)
    except (TypeError, ValueError):
        raise ProjectionError(f"retina_shape must be (rows, columns), got {retina_shape!r}") from None
    if rows < 1 or cols < 1:
        raise ProjectionError(f"retina_shape must be positive, got {retina_shape!r}")
    pupil_samples_unit_disk(pupil_samples)  # validates the count
    return RetinalSampling(
        shape=(rows, cols),
        half_field_tan=tuple(geometry.field_of_view_tan),
        focus_distance_mm=focus,
        pupil_offset_mm=offset,
        pupil_diameter_mm=float(pupil_diameter_mm),
        pupil_samples=int(pupil_samples),
    )


def _cache_path(cache_dir: Path, geometry: DisplayGeometry, sampling: RetinalSampling) -> Path:
    text = repr((_CACHE_VERSION, geometry.key(), sorted(asdict(sampling).items())))
    return Path(cache_dir) / f"P-{hashlib.sha256(text.encode()).hexdigest()[:24]}.npz"


def _trace_chunk(geometry, q, u, focus, rows_offset):
    """Trace every ray u -> q of a chunk; returns (retinal row, pixel) of rays that land."""
    d_e, d_l, f = geometry.eye_relief_mm, geometry.microlens_gap_mm, geometry.microlens_focal_length_mm
    slope = (q[:, None, :] - u[None, :, :]) / focus  # (R, S, 2)
    x_lens = u[None, :, :] + slope * d_e
    centre = geometry.lens_center(geometry.lens_index(x_lens, plane="lens"))
    x_display = x_lens + (slope - (x_lens - centre) / f) * d_l
    row, col = geometry.pixel_index(x_display)
    hit = row >= 0
    retinal = np.broadcast_to(np.arange(q.shape[0])[:, None] + rows_offset, hit.shape)
    return retinal[hit], row[hit] * geometry.display_width_px + col[hit]


def _trace(geometry: DisplayGeometry, sampling: RetinalSampling, progress) -> sp.csr_array:
    q = sampling.focus_points_mm()
    u = np.asarray(sampling.pupil_offset_mm) + 0.5 * sampling.pupil_diameter_mm * pupil_samples_unit_disk(
        sampling.pupil_samples
    )
    S = u.shape[0]
    M, N = q.shape[0], geometry.display_width_px * geometry.display_height_px
    rows_per_chunk = max(1, _RAYS_PER_CHUNK // S)
    blocks = []
    for start in range(0, M, rows_per_chunk):
        stop = min(M, start + rows_per_chunk)
        r, c = _trace_chunk(geometry, q[start:stop], u, sampling.focus_distance_mm, 0)
        block = sp.csr_array(
            (np.full(r.size, 1.0 / S, dtype=np.float32), (r, c)), shape=(stop - start, N)
        )
        block.sum_duplicates()
        blocks.append(block)
        if progress is not None:
            progress(stop, M)
    matrix = sp.vstack(blocks, format="csr", dtype=np.float32)
    return sp.csr_array(matrix)


def build_projection(
    geometry: DisplayGeometry,
    *,
    retina_shape=None,
    retina_oversample: float = 2.0,
    pupil_offset_mm=(0.0, 0.0),
    pupil_diameter_mm: float | None = None,
    accommodation_mm: float | None = None,
    pupil_samples: int = 64,
    cache: bool = True,
    cache_dir=None,
    progress=None,
) -> Projection:
    """Build (or load from the disk cache) the projection matrix P for one pupil.

    Parameters
    ----------
    geometry : DisplayGeometry
    retina_shape : (int, int), optional
        Retinal samples (rows, columns); default ``retina_oversample`` x the perceived resolution.
    retina_oversample : float
        Oversampling of the perceived resolution when ``retina_shape`` is not given.
    pupil_offset_mm : (float, float)
        Pupil centre relative to the eye box centre.
    pupil_diameter_mm : float, optional
        Default ``geometry.pupil_diameter_mm``.
    accommodation_mm : float, optional
        Distance d_a the eye focuses on; default the virtual screen distance d_v (in focus).
    pupil_samples : int
        Rays per retinal sample S, a square number (stratified concentric grid).
    cache : bool
        Load from / store to the on-disk cache, keyed on every input.
    cache_dir : path, optional
        Default :func:`default_cache_dir`.
    progress : callable(done_rows, total_rows), optional
        Called after each chunk of the trace.

    Returns
    -------
    Projection
        ``.matrix`` is a CSR float32 array of shape (M, H*W), ``.sampling`` the retinal sampling.

    Raises
    ------
    ProjectionError
        For a pupil that leaves the eye box, a non-square sample count or a bad retina shape.
    """
    sampling = _sampling_for(geometry, retina_shape, pupil_offset_mm, pupil_diameter_mm,
                             accommodation_mm, pupil_samples, retina_oversample)
    panel_shape = (geometry.display_height_px, geometry.display_width_px)
    path = _cache_path(Path(cache_dir) if cache_dir else default_cache_dir(), geometry, sampling)
    if cache and path.exists():
        try:
            matrix = sp.load_npz(path)
            log.debug("loaded P from %s", path)
            return Projection(sp.csr_array(matrix), sampling, panel_shape, 0.0, from_cache=True)
        except (OSError, ValueError) as exc:  # a damaged cache file is rebuilt, not fatal
            log.warning("ignoring unreadable projection cache %s: %s", path, exc)
    start = time.perf_counter()
    matrix = _trace(geometry, sampling, progress)
    seconds = time.perf_counter() - start
    log.info("built P %s with %d nonzeros in %.2f s", matrix.shape, matrix.nnz, seconds)
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
        sp.save_npz(tmp, matrix, compressed=False)
        os.replace(tmp, path)  # atomic: a reader never sees half a file
    return Projection(matrix, sampling, panel_shape, seconds)


def ideal_retina(view, geometry: DisplayGeometry, sampling: RetinalSampling) -> np.ndarray:
    """The ideal retinal image r of eq. S.4: the view sampled on the virtual screen.

    Each retinal direction's chief ray from the pupil centre meets the virtual screen at
    distance d_v; the view is looked up there (bilinear), black outside the screen.

    Returns
    -------
    ndarray, shape (M_y, M_x, 3), float32
    """
    texture = as_image(view, name="view")
    points = np.asarray(sampling.pupil_offset_mm) + geometry.screen_distance * sampling.directions_tan()
    uv, inside = screen_to_uv(points, geometry.screen_size, geometry.screen_offset_mm)
    image = sample_bilinear(texture, uv)
    image[~inside] = 0.0
    return image
