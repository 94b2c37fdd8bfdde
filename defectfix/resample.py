"""Reference resampler: a view image to a panel image (eq. S.1) with the eq. S.2 prefilter.

This is the NumPy reference that the GLSL shaders under ``defectfix/shaders`` mirror.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict

import numpy as np
from scipy import ndimage

from .optics import DisplayGeometry, pixel_centers_mm
from .texture import BilinearLookup, as_image, screen_to_uv

__all__ = ["resample_view", "antialias_view", "antialias_length", "antialias_samples"]


# The panel's lookup into a view (eq. S.1 for every pixel) per (geometry, view size): the same
# for every view a geometry shows, so a batch or a service resamples with four gathers.
_LOOKUPS: OrderedDict = OrderedDict()
_LOOKUPS_LOCK = threading.Lock()
_LOOKUPS_SIZE = 4


def _panel_lookup(geometry: DisplayGeometry, view_shape) -> tuple[BilinearLookup, np.ndarray]:
    """Eq. S.1's lookup of every panel pixel in a view of ``view_shape`` (H_v, W_v), and the
    pixels that see the virtual screen (and, with ``exclude_border``, a whole elemental image)."""
    key = (geometry.key(), tuple(int(n) for n in view_shape))
    with _LOOKUPS_LOCK:
        if key in _LOOKUPS:
            _LOOKUPS.move_to_end(key)
            return _LOOKUPS[key]
    x_s = pixel_centers_mm(geometry)
    index = geometry.lens_index(x_s, plane="display")
    x_l = geometry.lens_center(index)
    scale = (geometry.screen_distance - geometry.eye_relief_mm) / geometry.microlens_gap_mm
    x_v = x_l + scale * (x_s - x_l)
    uv, inside = screen_to_uv(x_v, geometry.screen_size, geometry.screen_offset_mm)
    if geometry.exclude_border:
        inside &= geometry.elemental_image_inside(index)
    entry = (BilinearLookup(uv, key[1]), inside)
    with _LOOKUPS_LOCK:
        _LOOKUPS[key] = entry
        while len(_LOOKUPS) > _LOOKUPS_SIZE:
            _LOOKUPS.popitem(last=False)
    return entry


def antialias_length(geometry: DisplayGeometry) -> tuple[float, float]:
    """Box filter length (x, y) in normalized texture units, eq. S.2.

    ``p_v = ((d_v - d_e) / d_l) (p / w_v)``: one pixel magnified onto the virtual screen.
    """
    scale = (geometry.screen_distance - geometry.eye_relief_mm) / geometry.microlens_gap_mm
    return tuple(scale * p / w for p, w in zip(geometry.pixel_pitch_mm, geometry.screen_size))


def antialias_samples(length: float, texels: int) -> int:
    """Taps of one prefilter pass when none are given: ``max(2, ceil(length * texels) + 1)``,
    enough that neighbouring taps are at most one texel apart."""
    return max(2, math.ceil(length * texels) + 1)


def _box_pass(texture: np.ndarray, length: float, samples: int, axis: int) -> np.ndarray:
    """One pass of the eq. S.2 filter: mean of ``samples`` bilinear taps spanning ``length``.

    Every texel's taps sit at the same offsets, so the mean of bilinear lookups with
    clamp-to-edge is one 1-D correlation with the taps' interpolation weights and edge
    replication ('nearest'): the shader's result, computed in one pass.
    """
    size = texture.shape[axis]
    step = length / (samples - 1)
    shifts = (step * np.arange(samples) - 0.5 * length) * size  # in texels
    base = np.floor(shifts).astype(np.int64)
    frac = shifts - base
    reach = int(max(abs(base.min()), abs(base.max() + 1)))
    weights = np.zeros(2 * reach + 1)  # centred kernel: index reach is offset 0
    np.add.at(weights, base + reach, (1 - frac) / samples)
    np.add.at(weights, base + 1 + reach, frac / samples)
    filtered = ndimage.correlate1d(texture.astype(np.float64), weights, axis=axis, mode="nearest")
    return filtered.astype(np.float32)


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
    nx = samples or antialias_samples(length_x, W)
    ny = samples or antialias_samples(length_y, H)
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

    which is looked up bilinearly in the view, the screen (size w_v) centred at o_v. Those
    lookups depend on the geometry and the view's size only: they are computed once for each
    and kept (a few), so resampling another view of the same size is four gathers and a blend.
    """
    texture = as_image(view, name="view")
    if antialias:
        texture = antialias_view(texture, geometry, samples=antialias_samples)
    lookup, inside = _panel_lookup(geometry, texture.shape[:2])  # made once per geometry and size
    panel = lookup(texture)
    panel[~inside] = 0.0
    return panel
