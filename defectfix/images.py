"""Bundled test images (from scikit-image's data module, no network) cropped to a display."""

from __future__ import annotations

import struct
import zlib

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
    """Read an image file (PNG, JPEG, TIFF, ...) as float32 (H, W, 3) in [0, 1].

    Raises
    ------
    ImageError
        If the file cannot be opened or decoded (one line saying why), or is no RGB image.
    """
    from skimage import io

    try:
        image = io.imread(path)
    except (OSError, ValueError, SyntaxError) as exc:
        raise ImageError(f"cannot read image {path}: {_read_failure(exc)}") from None
    return as_image(image, name=str(path))


def _read_failure(exc: Exception) -> str:
    """Why an image file could not be read, in one line.

    imageio answers a file that is no image at all with a list of plugins to install, which
    would send the user looking for software instead of at the file.
    """
    if isinstance(exc, OSError) and exc.strerror:  # no such file, a folder, no permission
        return exc.strerror
    first = (str(exc).strip().splitlines() or [""])[0]
    if not first or "backend" in first or "plugin" in first:
        return "not an image file of a format it decodes (PNG, JPEG, TIFF, BMP, ...)"
    return first


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def save_png16(path, image: np.ndarray) -> None:
    """Write a float image (H, W, 3) in [0, 1] as a 16-bit RGB PNG, values ``rint(65535 v)``.

    The file is assembled here (Pillow has no 16-bit RGB; pypng packs rows in Python, about
    ten times slower): rows unfiltered, deflated with zlib's run-length strategy, which
    compresses a panel image as well as the default strategy at a third of its time (its low
    bytes are noise that no match search finds). Any PNG reader decodes it.

    Raises
    ------
    ImageError
        If ``image`` is not (H, W, 3).
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise ImageError(f"a 16-bit PNG needs an image of shape (H, W, 3), got {image.shape}")
    H, W = image.shape[:2]
    rows = np.empty((H, 1 + 6 * W), dtype=np.uint8)
    rows[:, 0] = 0  # filter type None on every row
    samples = rows[:, 1:].view(">u2").reshape(H, W, 3)
    np.rint(np.clip(image, 0, 1) * 65535, out=samples, casting="unsafe")
    deflate = zlib.compressobj(6, zlib.DEFLATED, 15, 9, zlib.Z_RLE)
    idat = deflate.compress(rows) + deflate.flush()
    header = struct.pack(">IIBBBBB", W, H, 16, 2, 0, 0, 0)  # 16-bit, truecolour, no interlace
    with open(path, "wb") as handle:
        handle.write(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header) + _png_chunk(b"IDAT", idat)
                     + _png_chunk(b"IEND", b""))


def read_png16(path) -> np.ndarray:
    """Read an RGB PNG of any bit depth (pypng) as float32 (H, W, 3) in [0, 1]."""
    import png

    try:
        width, height, rows, info = png.Reader(filename=str(path)).asRGB()
        data = np.vstack([np.asarray(row, dtype=np.uint32) for row in rows])
    except (OSError, png.Error) as exc:
        raise ImageError(f"cannot read PNG {path}: {exc}") from None
    return (data.reshape(height, width, 3) / (2 ** info["bitdepth"] - 1)).astype(np.float32)
