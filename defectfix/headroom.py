"""Brightness headroom: give up some peak brightness so that defects can be compensated.

A stuck-dark pixel on bright content can only be compensated by its neighbours in the other
elemental images shining brighter; when they already show 1 (full drive) the solver's box
``0 <= m <= 1`` (eq. S.4) stops it. Mapping the content into ``[0, 1 - H]`` before correction
leaves every pixel a margin H to rise into, at the cost of a panel a fraction H dimmer: a
factory knob. The defects keep their stuck values (a hot pixel still shows 1, so on dimmed
content it stands out a little more).

H is a field of the correction's spec (:attr:`defectfix.spec.CorrectionSpec.headroom`);
:func:`defectfix.pipeline.correct_panel` dims the view and the resampled panel with
:func:`apply_headroom` before the solve, and ``H = 0`` changes nothing. Metrics of a dimmed
correction are against the dimmed defect-free panel (what the factory chose to show); the PSNR
*gain* over the uncorrected panel does not depend on that choice of reference brightness.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import DefectfixError

__all__ = ["validate_headroom", "apply_headroom", "MAX_HEADROOM"]

# More than half the brightness given up is not a display any more; a typo (5 for 5 %) is caught.
MAX_HEADROOM = 0.5


def validate_headroom(headroom) -> float:
    """The headroom H as a float in ``[0, MAX_HEADROOM]``.

    Raises
    ------
    DefectfixError
        For a non-number, NaN, a negative value or one above :data:`MAX_HEADROOM` (a fraction,
        not a percentage: 5 % is 0.05).
    """
    try:
        value = float(headroom)
    except (TypeError, ValueError):
        raise DefectfixError(f"headroom must be a number (a fraction of full brightness), got {headroom!r}") from None
    if not math.isfinite(value) or value < 0 or value > MAX_HEADROOM:
        raise DefectfixError(
            f"headroom must be a fraction in [0, {MAX_HEADROOM}] of full brightness (5 % is 0.05), got {headroom!r}"
        )
    return value


def apply_headroom(image, headroom: float) -> np.ndarray:
    """Map content from ``[0, 1]`` into ``[0, 1 - H]``: ``image * (1 - H)``, float32.

    Parameters
    ----------
    image : array_like
        A view or panel image in [0, 1].
    headroom : float
        H (see :func:`validate_headroom`).

    Returns
    -------
    ndarray, float32
        A new array for H > 0; for H = 0 the input as a float32 array (not copied when it
        already is one), values unchanged.
    """
    value = validate_headroom(headroom)
    image = np.asarray(image, dtype=np.float32)
    if value == 0.0:
        return image
    return image * np.float32(1.0 - value)
