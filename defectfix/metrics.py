"""Image-quality metrics of retinal images (PSNR and SSIM from scikit-image, data range 1)."""

from __future__ import annotations

import math

import numpy as np
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

__all__ = ["psnr", "ssim", "compare"]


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


def compare(image_true: np.ndarray, image_test: np.ndarray) -> dict:
    """``{'psnr_db': ..., 'ssim': ...}`` of one test image against its reference."""
    return {"psnr_db": psnr(image_true, image_test), "ssim": ssim(image_true, image_test)}
