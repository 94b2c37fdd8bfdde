"""Texture lookups with OpenGL conventions, shared by the resampler and the ideal retina.

A view image is a texture: normalized coordinates (u, v) in [0, 1], u to the right, v down the
rows (row 0 at the top, as images are stored), texel centres at (i + 0.5) / size, bilinear
filtering with clamp-to-edge. The GLSL shaders use the same conventions so that the two agree.
"""

from __future__ import annotations

import numpy as np

from .errors import ImageError

__all__ = ["as_image", "sample_bilinear", "screen_to_uv"]


def as_image(image, *, name: str = "image") -> np.ndarray:
    """Validate an RGB image and return it as float32 (H, W, 3) in [0, 1].

    Integer images are scaled by their dtype's maximum; a grey image (H, W) is repeated over
    three channels; an alpha channel is dropped.

    Raises
    ------
    ImageError
        If the shape is not (H, W), (H, W, 3) or (H, W, 4), or values are not finite.
    """
    array = np.asarray(image)
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] not in (3, 4) or min(array.shape[:2]) < 1:
        raise ImageError(f"{name} must have shape (H, W, 3), got {array.shape}")
    array = array[..., :3]
    if np.issubdtype(array.dtype, np.integer):
        array = array.astype(np.float32) / np.iinfo(array.dtype).max
    elif array.dtype == bool:
        array = array.astype(np.float32)
    array = np.asarray(array, dtype=np.float32)
    if not np.all(np.isfinite(array)):
        raise ImageError(f"{name} contains NaN or infinite values")
    return np.clip(array, 0.0, 1.0)


def sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup with clamp-to-edge, as ``texture()`` with GL_LINEAR does.

    Parameters
    ----------
    texture : ndarray, shape (H, W, C)
    uv : ndarray, shape (..., 2)
        Normalized coordinates (u right, v down).

    Returns
    -------
    ndarray, shape (..., C), float32
    """
    H, W = texture.shape[:2]
    s = uv[..., 0] * W - 0.5
    t = uv[..., 1] * H - 0.5
    s0 = np.floor(s)
    t0 = np.floor(t)
    fs = (s - s0)[..., None].astype(np.float32)
    ft = (t - t0)[..., None].astype(np.float32)
    x0 = np.clip(s0, 0, W - 1).astype(np.intp)
    x1 = np.clip(s0 + 1, 0, W - 1).astype(np.intp)
    y0 = np.clip(t0, 0, H - 1).astype(np.intp)
    y1 = np.clip(t0 + 1, 0, H - 1).astype(np.intp)
    top = texture[y0, x0] * (1 - fs) + texture[y0, x1] * fs
    bottom = texture[y1, x0] * (1 - fs) + texture[y1, x1] * fs
    return (top * (1 - ft) + bottom * ft).astype(np.float32)


def screen_to_uv(points_mm: np.ndarray, screen_size_mm, screen_offset_mm) -> tuple[np.ndarray, np.ndarray]:
    """Map points on the virtual screen plane (mm, y up) to texture (u, v) and an inside mask.

    The screen of size [w_v] is centred at [o_v]; points strictly inside it are 'inside' (as in
    Listing S.2, the border itself counts as outside).
    """
    rel = points_mm - np.asarray(screen_offset_mm)
    u = rel[..., 0] / screen_size_mm[0] + 0.5
    v = 0.5 - rel[..., 1] / screen_size_mm[1]
    inside = (u > 0) & (u < 1) & (v > 0) & (v < 1)
    return np.stack([u, v], axis=-1), inside
