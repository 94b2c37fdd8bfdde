"""Reference resampler: a view image to a panel image (eq. S.1) with the eq. S.2 prefilter.

This is the NumPy reference that the GLSL shaders under ``defectfix/shaders`` mirror.
"""

from __future__ import annotations

import math

import numpy as np

from .optics import DisplayGeometry, pixel_centers_mm
from .texture import as_image, sample_bilinear, screen_to_uv

__all__ = ["resample_view", "antialias_view", "antialias_length"]


def antialias_length(geometry: DisplayGeometry) -> tuple[float, float]:
    """Box filter length (x, y) in normalized texture units, eq. S.2.

    ``p_v = ((d_v - d_e) / d_l) (p / w_v)``: one pixel magnified onto the virtual screen.
    """
    scale = (geometry.screen_distance - geometry.eye_relief_mm) / geometry.microlens_gap_mm
    return tuple(scale * p / w for p, w in zip(geometry.pixel_pitch_mm, geometry.screen_size))


def _default_samples(length: float, texels: int) -> int:
    # Enough taps that neighbouring taps are at most one texel apart.
    return max(2, math.ceil(length * texels) + 1)


def _box_pass(texture: np.ndarray, length: float, samples: int, axis: int) -> np.ndarray:
    """One pass of Listing S.3's filter: mean of ``samples`` bilinear taps spanning ``length``."""
    H, W = texture.shape[:2]
    v, u = np.meshgrid((np.arange(H) + 0.5) / H, (np.arange(W) + 0.5) / W, indexing="ij")
    out = np.zeros_like(texture)
    step = length / (samples - 1)
    for i in range(samples):
        offset = step * i - 0.5 * length
        uv = np.stack([u + offset, v] if axis == 1 else [u, v + offset], axis=-1)
        out += sample_bilinear(texture, uv)
    return out / samples


def antialias_view(view, geometry: DisplayGeometry, *, samples: int | None = None) -> np.ndarray:
    """Separable box prefilter of eq. S.2 (two passes, horizontal then vertical).

    Parameters
    ----------
    view : array_like, shape (H_v, W_v, 3)
    geometry : DisplayGeometry
    samples : int, optional
        Taps per pass (Listing S.3's ``antialiasNumSamples``); by default enough that taps are
        at most one texel apart.

    Returns
    -------
    ndarray, shape (H_v, W_v, 3), float32
    """
    texture = as_image(view, name="view")
    length_x, length_y = antialias_length(geometry)
    H, W = texture.shape[:2]
    nx = samples or _default_samples(length_x, W)
    ny = samples or _default_samples(length_y, H)
    texture = _box_pass(texture, length_x, nx, axis=1)
    return _box_pass(texture, length_y, ny, axis=0)


def resample_view(view, geometry: DisplayGeometry, *, antialias: bool = True,
                  antialias_samples: int | None = None) -> np.ndarray:
    """Render a view image into the panel image of a near-eye light field display.

    Parameters
    ----------
    view : array_like, shape (H_v, W_v, 3)
        The image shown on the virtual screen, values in [0, 1] (integers are scaled).
    geometry : DisplayGeometry
    antialias : bool
        Apply the eq. S.2 box prefilter to the view first.
    antialias_samples : int, optional
        Taps per prefilter pass.

    Returns
    -------
    ndarray, shape (H, W, 3), float32
        The panel image m0; black where the ray leaves the virtual screen and, with
        ``geometry.exclude_border``, in elemental images cut by the display border.

    Notes
    -----
    For each pixel at x_s the owning lens is the one whose pupil-centred elemental image
    (pitch Delta w_s = w_l (d_e + d_l) / d_e) contains it; with that lens centre x_l, eq. S.1
    gives the point on the virtual screen

        x_v = x_l + ((d_v - d_e) / d_l) (x_s - x_l) - o_v,

    which is looked up bilinearly in the view, the screen (size w_v) centred at o_v.
    """
    texture = as_image(view, name="view")
    if antialias:
        texture = antialias_view(texture, geometry, samples=antialias_samples)
    x_s = pixel_centers_mm(geometry)
    index = geometry.lens_index(x_s, plane="display")
    x_l = geometry.lens_center(index)
    scale = (geometry.screen_distance - geometry.eye_relief_mm) / geometry.microlens_gap_mm
    x_v = x_l + scale * (x_s - x_l)
    uv, inside = screen_to_uv(x_v, geometry.screen_size, geometry.screen_offset_mm)
    if geometry.exclude_border:
        inside &= geometry.elemental_image_inside(index)
    panel = sample_bilinear(texture, uv)
    panel[~inside] = 0.0
    return panel
