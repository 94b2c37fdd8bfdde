"""Retinal defocus (seed Appendix D): how well the display reproduces out-of-focus blur.

A view image is the texture of a virtual plane at distance d_o; the eye accommodates at d_a.
The display's retinal image is the panel rendered by the resampler with its virtual screen at
d_o, seen through P built with the eye focused at d_a. The ideal retinal image is the texture
blurred by a disk of angular diameter ``pupil * |1/d_a - 1/d_o|`` (distances in metres, the
seed's Equation 14 in its primary text).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from .optics import DisplayGeometry
from .projection import RetinalSampling, ideal_retina

__all__ = [
    "blur_disk_diameter_rad",
    "disk_kernel",
    "ideal_defocused_retina",
    "comfort_zone_dioptres",
    "SHIBATA_2011",
]

#: Zone-of-comfort lines of Shibata, Kim, Hoffman & Banks (2011), as vergence distance (D)
#: = slope * focal distance (D) + intercept (D); 'near' bounds the near (high dioptre) side.
SHIBATA_2011 = {"near": (1.129, 0.442), "far": (1.035, -0.626)}


def blur_disk_diameter_rad(pupil_diameter_mm: float, object_mm: float, accommodation_mm: float) -> float:
    """Angular diameter of the retinal blur disk, pupil x |1/d_a - 1/d_o| (metres, radians)."""
    return (pupil_diameter_mm / 1000.0) * abs(1000.0 / accommodation_mm - 1000.0 / object_mm)


def disk_kernel(radius_samples: float, *, supersample: int = 8) -> np.ndarray:
    """Normalised disk of the given radius (in samples), pixel-area weighted by supersampling.

    A radius below half a sample gives the identity kernel [[1]].
    """
    if radius_samples < 0.5:
        return np.ones((1, 1))
    half = math.ceil(radius_samples)
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    grid = np.arange(-half, half + 1)
    fine = (grid[:, None] + offsets[None, :]).ravel()
    yy, xx = np.meshgrid(fine, fine, indexing="ij")
    inside = (xx ** 2 + yy ** 2 <= radius_samples ** 2).astype(np.float64)
    n = grid.size
    kernel = inside.reshape(n, supersample, n, supersample).sum(axis=(1, 3))
    return kernel / kernel.sum()


def ideal_defocused_retina(view, geometry: DisplayGeometry, sampling: RetinalSampling,
                           *, object_mm: float, accommodation_mm: float) -> np.ndarray:
    """The texture on a plane at d_o as the eye focused at d_a sees it (disk blur).

    Parameters
    ----------
    view : array_like, shape (H_v, W_v, 3)
    geometry : DisplayGeometry
        Supplies the pupil diameter and the screen size; the screen is moved to ``object_mm``.
    sampling : RetinalSampling
        The retinal grid (directions) to render on.
    object_mm, accommodation_mm : float
        d_o and d_a.

    Returns
    -------
    ndarray, shape (M_y, M_x, 3), float32
    """
    sharp = ideal_retina(view, geometry.replace(screen_distance_mm=object_mm), sampling)
    diameter = blur_disk_diameter_rad(sampling.pupil_diameter_mm, object_mm, accommodation_mm)
    spacing = 2 * math.atan(sampling.half_field_tan[0]) / sampling.shape[1]  # radians per sample
    kernel = disk_kernel(0.5 * diameter / spacing)
    if kernel.size == 1:
        return sharp
    blurred = [ndimage.convolve(sharp[..., c].astype(np.float64), kernel, mode="nearest") for c in range(3)]
    return np.stack(blurred, axis=-1).astype(np.float32)


def comfort_zone_dioptres(focal_dioptres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(near, far) vergence boundaries in dioptres of Shibata et al.'s zone of comfort."""
    focal = np.asarray(focal_dioptres, dtype=float)
    (m_near, t_near), (m_far, t_far) = SHIBATA_2011["near"], SHIBATA_2011["far"]
    return m_near * focal + t_near, m_far * focal + t_far
