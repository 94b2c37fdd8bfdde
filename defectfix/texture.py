"""Texture lookups with OpenGL conventions, shared by the resampler and the ideal retina.

A view image is a texture: normalized coordinates (u, v) in [0, 1], u to the right, v down the
rows (row 0 at the top, as images are stored), texel centres at (i + 0.5) / size, bilinear
filtering with clamp-to-edge. The GLSL shaders use the same conventions so that the two agree.
"""

from __future__ import annotations

import numpy as np

from .errors import ImageError

__all__ = ["as_image", "sample_bilinear", "BilinearLookup", "screen_to_uv"]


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


class BilinearLookup:
    """A bilinear lookup with clamp-to-edge at fixed coordinates, applied to many textures.

    The texel indices and weights depend only on the coordinates and the texture size, so a
    resampler that maps every view of one size through one geometry computes them once; each
    lookup is then four gathers and the blend. The arithmetic is :func:`sample_bilinear`'s
    (float32 weights, the same expressions), so the results are identical.

    Parameters
    ----------
    uv : ndarray, shape (..., 2)
        Normalized coordinates (u right, v down).
    shape : (int, int)
        The texture's (H, W).
    """

    def __init__(self, uv: np.ndarray, shape):
        H, W = (int(n) for n in shape)
        self.shape = (H, W)
        self.out_shape = uv.shape[:-1]
        s = uv[..., 0].reshape(-1) * W - 0.5
        t = uv[..., 1].reshape(-1) * H - 0.5
        s0 = np.floor(s)
        t0 = np.floor(t)
        self.fs = (s - s0)[:, None].astype(np.float32)
        self.ft = (t - t0)[:, None].astype(np.float32)
        index = np.int32 if H * W < 2 ** 31 else np.intp
        x0 = np.clip(s0, 0, W - 1).astype(index)
        x1 = np.clip(s0 + 1, 0, W - 1).astype(index)
        y0 = np.clip(t0, 0, H - 1).astype(index) * W
        y1 = np.clip(t0 + 1, 0, H - 1).astype(index) * W
        # flat texel index of each tap: (y0, x0), (y0, x1), (y1, x0), (y1, x1)
        self.taps = (y0 + x0, y0 + x1, y1 + x0, y1 + x1)

    def __call__(self, texture: np.ndarray) -> np.ndarray:
        """The lookup in ``texture`` (H, W, C), shape (..., C), float32."""
        if texture.shape[:2] != self.shape:
            raise ImageError(f"this lookup is for a {self.shape} texture, got {texture.shape[:2]}")
        flat = texture.reshape(self.shape[0] * self.shape[1], -1)
        a, b, c, d = (np.take(flat, tap, axis=0) for tap in self.taps)
        fs, ft = self.fs, self.ft
        top = a * (1 - fs) + b * fs
        bottom = c * (1 - fs) + d * fs
        out = (top * (1 - ft) + bottom * ft).astype(np.float32, copy=False)
        return out.reshape(*self.out_shape, flat.shape[1])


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
    return BilinearLookup(uv, texture.shape[:2])(texture)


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
