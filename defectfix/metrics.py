"""Image-quality metrics of retinal images (scikit-image's PSNR and SSIM, data range 1).

:func:`psnr`, :func:`ssim` and :func:`compare` measure one image against a reference;
:class:`RetinalMetrics` holds what :func:`defectfix.pipeline.correct_panel` measures from one
pupil. The records read by attribute (``m.against_panel.corrected.psnr_db``) and, for code
written against the JSON layout of ``metrics.json``, by key (``m["against_panel"]["corrected"]
["psnr_db"]``); :meth:`RetinalMetrics.to_dict` gives that layout as plain dicts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from skimage.metrics import structural_similarity

__all__ = ["psnr", "ssim", "compare", "ReferenceImage", "ImageQuality", "RetinalComparison",
           "RetinalMetrics"]

# scikit-image's SSIM constants (its defaults, which :func:`ssim` uses): a 7 x 7 uniform window,
# sample covariance, K1 = 0.01, K2 = 0.03 at data range 1.
_WINDOW = 7
_PAD = (_WINDOW - 1) // 2
_COV_NORM = _WINDOW ** 2 / (_WINDOW ** 2 - 1)
_C1 = 0.01 ** 2
_C2 = 0.03 ** 2


def _psnr64(a: np.ndarray, b: np.ndarray) -> float:
    """:func:`psnr` of two float64 images of one shape.

    scikit-image's ``peak_signal_noise_ratio(a, b, data_range=1.0)``, its expressions in its
    order (the same float; tested against it): importing it imports ``scipy.stats``, about a
    second of every batch worker's start.
    """
    if np.array_equal(a, b):
        return math.inf
    mse = np.mean((a - b) ** 2, dtype=np.float64)
    return float(10 * np.log10((1.0 ** 2) / mse))


def psnr(image_true: np.ndarray, image_test: np.ndarray) -> float:
    """PSNR in dB (float64 accumulation, data range 1); ``inf`` for identical images."""
    a = np.asarray(image_true, dtype=np.float64)
    b = np.asarray(image_test, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"images of different shapes: {a.shape} and {b.shape}")
    return _psnr64(a, b)


def ssim(image_true: np.ndarray, image_test: np.ndarray) -> float:
    """Mean SSIM over the three channels (scikit-image defaults, 7 x 7 window)."""
    a = np.asarray(image_true, dtype=np.float64)
    b = np.asarray(image_test, dtype=np.float64)
    return float(structural_similarity(a, b, data_range=1.0, channel_axis=-1))


# Elements per block of :func:`_ssim_terms`: its dozen temporaries of a block stay in cache.
_TERMS_BLOCK = 16384


def _ssim_terms(ux, uy, uxx, uyy, uxy):
    """scikit-image's SSIM map from the window means (the same expressions, in its order).

    Each element's value is the same IEEE operations on the same operands as scikit-image's
    ``2 * ux * uy + C1`` ... ``(A1 * A2) / D``; they are only evaluated in place, a block of
    elements at a time, so that the temporaries stay in cache (the map of a magnifier view has
    hundreds of thousands of elements).
    """
    shape = np.broadcast_shapes(ux.shape, uy.shape, uxx.shape, uyy.shape, uxy.shape)
    out = np.empty(shape, dtype=np.float64)
    flat_out = out.reshape(-1)
    inputs = [np.broadcast_to(a, shape).reshape(-1) for a in (ux, uy, uxx, uyy, uxy)]  # copies if strided
    for start in range(0, flat_out.size, _TERMS_BLOCK):
        block = slice(start, start + _TERMS_BLOCK)
        x, y, xx, yy, xy = (a[block] for a in inputs)
        vx = x * x                      # vx = cov_norm * (uxx - ux * ux)
        np.subtract(xx, vx, out=vx)
        vx *= _COV_NORM
        vy = y * y                      # vy = cov_norm * (uyy - uy * uy)
        np.subtract(yy, vy, out=vy)
        vy *= _COV_NORM
        a1 = x * y                      # vxy = cov_norm * (uxy - ux * uy)
        a2 = xy - a1
        a2 *= _COV_NORM
        a2 *= 2                         # A2 = 2 * vxy + C2
        a2 += _C2
        np.multiply(2 * x, y, out=a1)   # A1 = 2 * ux * uy + C1
        a1 += _C1
        b1 = x * x                      # B1 = ux ** 2 + uy ** 2 + C1
        b1 += y * y
        b1 += _C1
        vx += vy                        # B2 = vx + vy + C2
        vx += _C2
        a1 *= a2                        # S = (A1 * A2) / (B1 * B2)
        b1 *= vx
        np.divide(a1, b1, out=flat_out[block])
    return out


class ReferenceImage:
    """A reference image whose PSNR and SSIM against many test images cost less than :func:`compare`.

    What depends on the reference alone is computed once: its float64 copy and its SSIM window
    means of ``x`` and ``x^2``. A test image then costs only the rest, in one of two ways.

    *Dense* differences (a retinal image against its reference): the window means of ``y``,
    ``y^2`` and ``x y`` per channel (three of scikit-image's five filters) and scikit-image's
    own expressions in its order, so the result is :func:`compare`'s bit for bit.

    *Sparse* differences: a conventional magnifier's defective view
    (:func:`defectfix.pipeline.magnifier_view`) differs from its clean view at the defective
    pixels only, a few percent of a panel. For ``y = x + e`` with a sparse difference ``e``
    the SSIM window sums of ``y``, ``y^2`` and ``x y`` are the reference's plus the window sums
    of ``e``, ``2 x e + e^2`` and ``x e``, which are scattered from the nonzeros of ``e`` alone.
    Where no window touches a difference the SSIM map is 1 (numerator and denominator are the
    same expression), so the mean needs only the windows that do. The result is
    scikit-image's (:func:`ssim`, :func:`psnr`) up to float64 rounding (about 1e-12; tested
    against it): scikit-image's filters are running sums along each line, whose rounding
    depends on the whole line.

    Parameters
    ----------
    image : ndarray, shape (H, W, C)
        The reference (``image_true`` of :func:`compare`), at least 7 x 7.
    dense_fraction : float
        When more than this fraction of the test image's values differ, :meth:`compare` takes
        the dense way (the scatter would cost more than the filters); 0: always the dense way
        (exactly :func:`compare`'s values).
    window_means : (ndarray, ndarray), optional
        The :attr:`window_means` of a reference made from an equal image (another process's,
        say): taken instead of filtering the image again. Not checked against it.
    """

    def __init__(self, image: np.ndarray, *, dense_fraction: float = 0.1, window_means=None):
        from scipy.ndimage import uniform_filter

        self.image = np.asarray(image)
        if self.image.ndim != 3 or min(self.image.shape[:2]) < _WINDOW:
            raise ValueError(f"a reference image must have shape (H, W, C) with H, W >= {_WINDOW}, "
                             f"got {self.image.shape}")
        x = self._x = self.image.astype(np.float64)
        if window_means is not None:
            self._ux, self._uxx = (np.asarray(m, dtype=np.float64) for m in window_means)
            if self._ux.shape != x.shape or self._uxx.shape != x.shape:
                raise ValueError(f"window means of shapes {self._ux.shape} and {self._uxx.shape} "
                                 f"for an image of shape {x.shape}")
        else:
            size = (_WINDOW, _WINDOW, 1)  # per channel, as scikit-image's channel_axis does
            # the same values as scikit-image's per-channel 2-D filters: a size-1 axis is skipped
            # and each line is filtered alone
            self._ux = uniform_filter(x, size=size)
            self._uxx = uniform_filter(x * x, size=size)
        self.dense_fraction = float(dense_fraction)

    @property
    def window_means(self) -> tuple:
        """The reference's SSIM window means of ``x`` and ``x^2`` (float64, its shape): what
        depends on the reference alone, for ``ReferenceImage(image, window_means=...)``."""
        return self._ux, self._uxx

    def compare(self, image_test: np.ndarray) -> ImageQuality:
        """PSNR and SSIM of ``image_test`` against the reference (:func:`compare`'s values)."""
        y = np.asarray(image_test)
        if y.shape != self.image.shape:
            raise ValueError(f"test image has shape {y.shape}, the reference {self.image.shape}")
        changed = y != self.image
        count = int(np.count_nonzero(changed))
        if count == 0:
            return ImageQuality(math.inf, 1.0)
        if count > self.dense_fraction * y.size:
            return self._compare_dense(y.astype(np.float64))
        rows, cols, chans = np.nonzero(changed)
        return self.compare_changes(rows, cols, chans, y[rows, cols, chans])

    def compare_changes(self, rows, cols, chans, values) -> ImageQuality:
        """PSNR and SSIM of the reference with ``values`` at ``(rows, cols, chans)`` (the sparse way).

        What :meth:`compare` does for a test image that differs from the reference at those
        places only, without the test image: a defect map's fixed sub-pixels and values, say.
        The places must be distinct; places whose value equals the reference's change nothing.
        """
        rows, cols, chans = (np.asarray(v, dtype=np.intp).reshape(-1) for v in (rows, cols, chans))
        x = self._x[rows, cols, chans]
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        differs = v != x
        if not differs.all():
            rows, cols, chans, x, v = rows[differs], cols[differs], chans[differs], x[differs], v[differs]
        if rows.size == 0:
            return ImageQuality(math.inf, 1.0)
        if rows.size > self.dense_fraction * self.image.size:  # as compare() decides
            y = self._x.copy()
            y[rows, cols, chans] = v
            return self._compare_dense(y)
        e = v - x
        mse = float(np.sum(e * e)) / self.image.size
        return ImageQuality(10 * math.log10(1.0 / mse), self._ssim(rows, cols, chans, x, e))

    def _compare_dense(self, y: np.ndarray) -> ImageQuality:
        """:func:`compare` of a float64 test image, with the reference's filters reused."""
        from scipy.ndimage import uniform_filter

        x = self._x
        channels = []
        for c in range(x.shape[2]):  # scikit-image's channel_axis loop, on 2-D slices
            xc, yc = x[..., c], y[..., c]
            ux, uxx = self._ux[..., c], self._uxx[..., c]
            uy = uniform_filter(yc, size=_WINDOW)
            uyy = uniform_filter(yc * yc, size=_WINDOW)
            uxy = uniform_filter(xc * yc, size=_WINDOW)
            s_map = _ssim_terms(ux, uy, uxx, uyy, uxy)
            channels.append(s_map[_PAD:-_PAD, _PAD:-_PAD].mean(dtype=np.float64))
        return ImageQuality(_psnr64(x, y), float(np.array(channels, dtype=np.float64).mean()))

    def _ssim(self, rows, cols, chans, x, e) -> float:
        H, W, C = self.image.shape
        n = rows.size
        index = np.int32 if H * W * C < 2 ** 31 else np.int64  # halves the sort's traffic
        # every window centre (row + dy, col + dx) a difference reaches, as a flat index; those
        # outside the image or within the border scikit-image crops are dropped
        offsets = np.arange(-_PAD, _PAD + 1, dtype=index)
        cy = rows.astype(index)[None, :] + offsets[:, None]
        cx = cols.astype(index)[None, :] + offsets[:, None]
        flat = ((cy[:, None, :] * W + cx[None, :, :]) * C + chans.astype(index)).reshape(-1)
        keep = (((cy >= _PAD) & (cy < H - _PAD))[:, None, :]
                & ((cx >= _PAD) & (cx < W - _PAD))[None, :, :]).reshape(-1)
        source = np.broadcast_to(np.arange(n, dtype=index), (_WINDOW, _WINDOW, n)).reshape(-1)
        if not keep.all():
            flat, source = flat[keep], source[keep]
        # window sums of e, x e and e^2 per centre: sort by centre, add each run
        order = np.argsort(flat, kind="stable")
        flat, source = flat[order], source[order]
        starts = np.flatnonzero(np.concatenate(([True], flat[1:] != flat[:-1])))
        centres = flat[starts]
        s_e, s_xe, s_ee = (np.add.reduceat(v[source], starts) / _WINDOW ** 2 for v in (e, x * e, e * e))
        ux = self._ux.reshape(-1)[centres]
        uxx = self._uxx.reshape(-1)[centres]
        s_map = _ssim_terms(ux, ux + s_e, uxx, uxx + 2 * s_xe + s_ee, uxx + s_xe)
        # per channel: (sum over the windows a difference reaches + 1 for every other) / windows
        channel = centres % C
        touched = np.bincount(channel, minlength=C)
        total = np.bincount(channel, weights=s_map, minlength=C)
        windows = (H - 2 * _PAD) * (W - 2 * _PAD)
        return float(np.mean((total + (windows - touched)) / windows))


class _Record(Mapping):
    """Read-only key access to a record's :meth:`to_dict` fields (the metrics.json layout)."""

    def _keys(self) -> tuple:
        raise NotImplementedError

    def __getitem__(self, key):
        if key not in self._keys():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self):
        return iter(self._keys())

    def __len__(self) -> int:
        return len(self._keys())


@dataclass(frozen=True, eq=True)
class ImageQuality(_Record):
    """One test image against its reference.

    Attributes
    ----------
    psnr_db : float
        PSNR in dB; ``inf`` when the images are identical.
    ssim : float
        Mean SSIM over the three channels.
    """

    psnr_db: float
    ssim: float

    __hash__ = None  # a record of measurements, compared by value

    def _keys(self) -> tuple:
        return ("psnr_db", "ssim")

    def to_dict(self) -> dict:
        """``{'psnr_db': ..., 'ssim': ...}``."""
        return {"psnr_db": self.psnr_db, "ssim": self.ssim}


def compare(image_true: np.ndarray, image_test: np.ndarray) -> ImageQuality:
    """PSNR and SSIM of one test image against its reference (also readable as
    ``{'psnr_db': ..., 'ssim': ...}``)."""
    return ImageQuality(psnr(image_true, image_test), ssim(image_true, image_test))


@dataclass(frozen=True, eq=True)
class RetinalComparison(_Record):
    """Each retinal image of a correction against one reference retinal image.

    Attributes
    ----------
    defective : ImageQuality
        The uncorrected (defective) panel's retinal image.
    corrected : ImageQuality
        The corrected panel's.
    defect_free : ImageQuality or None
        The defect-free panel's; None when it is the reference itself.
    """

    defective: ImageQuality
    corrected: ImageQuality
    defect_free: ImageQuality | None = None

    __hash__ = None

    def _keys(self) -> tuple:
        names = ("defect_free", "defective", "corrected")
        return tuple(name for name in names if getattr(self, name) is not None)

    def to_dict(self) -> dict:
        """``{'defect_free'?: {...}, 'defective': {...}, 'corrected': {...}}``."""
        return {name: getattr(self, name).to_dict() for name in self._keys()}


@dataclass(frozen=True, eq=True)
class RetinalMetrics(_Record):
    """What one pupil sees of a correction, measured over its fully lit region.

    Attributes
    ----------
    pupil_offset_mm : (float, float)
        The pupil centre in the eye box.
    region : (slice, slice)
        Rows and columns of the retinal image the metrics cover
        (:func:`defectfix.pipeline.lit_region`).
    against_panel : RetinalComparison
        Against the retinal image of the defect-free panel (what correction aims for).
    against_ideal : RetinalComparison
        Against the ideal retinal image (the view itself), including the defect-free panel.
    retina : dict of str to ndarray (M_y, M_x, 3)
        The retinal images measured ('ideal', 'defect_free', 'defective', 'corrected'); not
        part of :meth:`to_dict`.
    """

    pupil_offset_mm: tuple
    region: tuple
    against_panel: RetinalComparison
    against_ideal: RetinalComparison
    retina: dict = field(default_factory=dict, compare=False, repr=False)

    __hash__ = None

    def _keys(self) -> tuple:
        return ("pupil_offset_mm", "region", "against_panel", "against_ideal")

    def __getitem__(self, key):
        if key == "region":  # by key, the metrics.json layout
            return self.region_dict()
        return super().__getitem__(key)

    def region_dict(self) -> dict:
        """``{'rows': [start, stop], 'columns': [start, stop]}`` of :attr:`region`."""
        rows, columns = self.region
        return {"rows": [rows.start, rows.stop], "columns": [columns.start, columns.stop]}

    def to_dict(self) -> dict:
        """The metrics.json layout: plain dicts, lists and floats."""
        return {
            "pupil_offset_mm": [float(v) for v in self.pupil_offset_mm],
            "region": self.region_dict(),
            "against_panel": self.against_panel.to_dict(),
            "against_ideal": self.against_ideal.to_dict(),
        }
