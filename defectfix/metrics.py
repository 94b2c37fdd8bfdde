"""Image-quality metrics of retinal images (PSNR and SSIM from scikit-image, data range 1).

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
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

__all__ = ["psnr", "ssim", "compare", "ImageQuality", "RetinalComparison", "RetinalMetrics"]


def psnr(image_true: np.ndarray, image_test: np.ndarray) -> float:
    """PSNR in dB (float64 accumulation); ``inf`` for identical images."""
    a = np.asarray(image_true, dtype=np.float64)
    b = np.asarray(image_test, dtype=np.float64)
    if np.array_equal(a, b):
        return math.inf
    return float(peak_signal_noise_ratio(a, b, data_range=1.0))


def ssim(image_true: np.ndarray, image_test: np.ndarray) -> float:
    """Mean SSIM over the three channels (scikit-image defaults, 7 x 7 window)."""
    a = np.asarray(image_true, dtype=np.float64)
    b = np.asarray(image_test, dtype=np.float64)
    return float(structural_similarity(a, b, data_range=1.0, channel_axis=-1))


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
