"""Bundled test images (from scikit-image's data module, no network) cropped to a display."""

from __future__ import annotations

import numpy as np

from .errors import ImageError
from .texture import as_image

__all__ = ["TEST_IMAGES", "test_image", "load_image", "crop_to_aspect"]

#: Names of scikit-image colour images shipped with the package (no download needed).
TEST_IMAGES = ("astronaut", "coffee", "chelsea", "rocket")


def crop_to_aspect(image: np.ndarray, aspect: float) -> np.ndarray:
    """Centre crop of ``image`` (H, W, C) to width / height = ``aspect``."""
    H, W = image.shape[:2]
    if W / H > aspect:
        w = max(1, round(H * aspect))
        x0 = (W - w) // 2
        return image[:, x0:x0 + w]
    h = max(1, round(W / aspect))
    y0 = (H - h) // 2
    return image[y0:y0 + h]


def test_image(name: str = "astronaut", *, aspect: float | None = None) -> np.ndarray:
    """A bundled scikit-image colour image as float32 (H, W, 3), optionally cropped to an aspect.

    Raises
    ------
    ImageError
        For an unknown name.
    """
    if name not in TEST_IMAGES:
        raise ImageError(f"unknown test image {name!r}; bundled: {', '.join(TEST_IMAGES)}")
    from skimage import data

    image = as_image(getattr(data, name)(), name=name)
    return crop_to_aspect(image, aspect) if aspect else image


def load_image(path) -> np.ndarray:
    """Read an image file (PNG, JPEG, TIFF, ...) as float32 (H, W, 3) in [0, 1]."""
    from skimage import io

    try:
        image = io.imread(path)
    except (OSError, ValueError, SyntaxError) as exc:
        raise ImageError(f"cannot read image {path}: {exc}") from None
    return as_image(image, name=str(path))


def save_png16(path, image: np.ndarray) -> None:
    """Write a float image (H, W, 3) in [0, 1] as a 16-bit RGB PNG (pypng; Pillow has no 16-bit RGB)."""
    import png

    image = np.asarray(image)
    H, W = image.shape[:2]
    data = np.rint(np.clip(image, 0, 1) * 65535).astype(np.uint16)
    png.from_array(data.reshape(H, W * 3), "RGB;16").save(str(path))


def read_png16(path) -> np.ndarray:
    """Read an RGB PNG of any bit depth (pypng) as float32 (H, W, 3) in [0, 1]."""
    import png

    try:
        width, height, rows, info = png.Reader(filename=str(path)).asRGB()
        data = np.vstack([np.asarray(row, dtype=np.uint32) for row in rows])
    except (OSError, png.Error) as exc:
        raise ImageError(f"cannot read PNG {path}: {exc}") from None
    return (data.reshape(height, width, 3) / (2 ** info["bitdepth"] - 1)).astype(np.float32)
