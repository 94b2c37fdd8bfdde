"""Eye-box robustness: per-pupil evaluation of a corrected panel over a grid of pupil positions.

The seed's correction (Appendix E) is optimised for one known pupil position. A factory cannot
assume eye tracking, so defectfix can solve over P stacked for a grid of pupil positions
(:func:`defectfix.pupils.projection_for`) and evaluates any panel on a finer grid. Pupil specs
are read by :func:`defectfix.pupils.parse_pupils`.
"""

from __future__ import annotations

import numpy as np

from .errors import ProjectionError
from .metrics import psnr
from .projection import EyeboxProjection

__all__ = ["eyebox_psnr", "plot_eyebox_psnr"]


def eyebox_psnr(panels: dict, reference: np.ndarray, projection: EyeboxProjection) -> dict:
    """PSNR (dB) of each panel's retinal image against the reference panel's, per pupil.

    Parameters
    ----------
    panels : dict of str -> ndarray (H, W, 3)
        E.g. uncorrected, single-pupil, eye-box-robust and localized corrections.
    reference : ndarray, shape (H, W, 3)
        The defect-free panel m0.
    projection : EyeboxProjection
        The evaluation grid (may be finer than the one solved for).

    Returns
    -------
    dict of str -> ndarray, shape (K,)
        Over each pupil's fully lit field (:func:`defectfix.pipeline.lit_region`).
    """
    from .pipeline import lit_region

    out = {name: np.zeros(projection.n_pupils) for name in panels}
    for k, block in enumerate(projection.blocks):
        box = lit_region(block)
        ref = block.retina_image(reference)[box]
        for name, panel in panels.items():
            out[name][k] = psnr(ref, block.retina_image(panel)[box])
    return out


def plot_eyebox_psnr(results: dict, offsets_mm: np.ndarray, path, *, title: str = "") -> None:
    """One heat map per panel of PSNR over the pupil positions (a square grid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = int(round(np.sqrt(len(offsets_mm))))
    if n * n != len(offsets_mm):
        raise ProjectionError("heat maps need a square grid of pupil positions")
    xs = offsets_mm[:, 0].reshape(n, n)
    ys = offsets_mm[:, 1].reshape(n, n)
    finite = np.concatenate([v[np.isfinite(v)] for v in results.values()])
    vmin, vmax = float(finite.min()), float(finite.max())
    fig, axes = plt.subplots(1, len(results), figsize=(3.6 * len(results), 3.4), constrained_layout=True)
    axes = np.atleast_1d(axes)
    half = (xs[0, 1] - xs[0, 0]) / 2 if n > 1 else 0.5
    extent = (xs.min() - half, xs.max() + half, ys.min() - half, ys.max() + half)
    for ax, (name, values) in zip(axes, results.items()):
        image = ax.imshow(values.reshape(n, n), extent=extent, vmin=vmin, vmax=vmax, cmap="magma")
        ax.set_title(f"{name}\nworst {np.min(values):.1f} dB, mean {np.mean(values):.1f} dB", fontsize=9)
        ax.set_xlabel("pupil x (mm)")
        ax.set_ylabel("pupil y (mm)")
    fig.colorbar(image, ax=list(axes), label="PSNR vs defect-free panel (dB)")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=100)
    plt.close(fig)
