"""The glue: view image + defect map + geometry -> corrected panel, retinal images, metrics."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

import solvers

from .defects import DefectMap
from .errors import DefectMapError, DefectfixError
from .metrics import compare
from .optics import DisplayGeometry
from .projection import Projection, build_projection, ideal_retina
from .resample import resample_view
from .texture import as_image

__all__ = ["CorrectionResult", "correct_panel", "magnifier_view", "lit_region", "TARGETS"]

TARGETS = ("panel", "ideal")


@dataclass
class CorrectionResult:
    """What :func:`correct_panel` produces.

    Attributes
    ----------
    corrected_panel : ndarray, shape (H, W, 3)
        m_hat, the panel to show.
    panel : ndarray, shape (H, W, 3)
        m0, the resampled view a defect-free panel would show.
    defective_panel : ndarray, shape (H, W, 3)
        m0 with the defects' fixed values in place (what the panel shows uncorrected).
    retina : dict of ndarray (M_y, M_x, 3)
        'ideal', 'defect_free', 'defective', 'corrected' retinal images.
    metrics : dict
        PSNR / SSIM of each retinal image against both targets (over :func:`lit_region`), the conventional-magnifier
        baseline, the solver's iterations, time and KKT residual, and the defect counts.
    solver_result : solvers.SolverResult
    projection : Projection
    """

    corrected_panel: np.ndarray
    panel: np.ndarray
    defective_panel: np.ndarray
    retina: dict
    metrics: dict
    solver_result: object
    projection: Projection
    timings_s: dict = field(default_factory=dict)


def magnifier_view(view, defects: DefectMap) -> tuple[np.ndarray, np.ndarray]:
    """What a conventional magnifier HMD shows: the view at panel resolution, clean and defective.

    A simple magnifier maps each panel pixel to one retinal point, so a defect cannot be
    compensated: the retinal image is the defective panel itself.
    """
    from skimage.transform import resize

    clean = resize(as_image(view, name="view"), (defects.height, defects.width, 3),
                   anti_aliasing=True).astype(np.float32)
    return clean, np.where(defects.fixed_mask, defects.fixed_values, clean).astype(np.float32)


def lit_region(projection: Projection, *, threshold: float = 0.99) -> tuple[slice, slice]:
    """Bounding box of the retinal samples whose whole pupil sees the display (row sum >= threshold).

    Near the border of the field part of the pupil looks past the display, so those samples are
    dimmer whatever the panel shows; metrics against the ideal retina would measure that
    vignetting rather than the defects, so every metric is taken over this box.
    """
    sums = np.asarray(projection.matrix.sum(axis=1)).reshape(projection.retina_shape)
    lit = sums >= threshold
    if not lit.any():
        return slice(None), slice(None)
    rows, cols = np.nonzero(lit.any(axis=1))[0], np.nonzero(lit.any(axis=0))[0]
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def _check_fits(defects: DefectMap, geometry: DisplayGeometry):
    expected = (geometry.display_width_px, geometry.display_height_px)
    if (defects.width, defects.height) != expected:
        raise DefectMapError(
            f"defect map is for a {defects.width} x {defects.height} panel but the geometry's "
            f"display is {expected[0]} x {expected[1]}"
        )


def correct_panel(
    view,
    defects: DefectMap,
    geometry: DisplayGeometry | None = None,
    *,
    projection: Projection | None = None,
    solver: str = "sart",
    iterations: int = 30,
    tol: float = 1e-5,
    target: str = "panel",
    antialias: bool = True,
    solver_options: dict | None = None,
    callback=None,
    projection_options: dict | None = None,
) -> CorrectionResult:
    """Correct one panel's defects for one pupil (eq. S.4).

    Parameters
    ----------
    view : array_like, shape (H_v, W_v, 3)
        The image to show on the virtual screen.
    defects : DefectMap
        Must match the geometry's panel size.
    geometry : DisplayGeometry, optional
        Default the prototype.
    projection : Projection, optional
        A prebuilt P (reuse it across panels that share a geometry); built (or loaded from the
        cache) with ``projection_options`` otherwise.
    solver : str
        A name from ``solvers.available()``.
    iterations, tol : int, float
        Solver stopping rule (maximum iterations, relative change).
    target : {'panel', 'ideal'}
        'panel' = P m0, what a defect-free panel shows the eye; 'ideal' = the view sampled on
        the virtual screen along each retinal direction (eq. S.4's r; sharp whatever the
        accommodation, see :func:`defectfix.projection.ideal_retina`).
    antialias : bool
        Prefilter the view (eq. S.2) before resampling.
    solver_options : dict, optional
        Extra hyperparameters for the solver (e.g. ``relaxation``).
    callback : callable, optional
        Passed to the solver (called after every iteration).

    Returns
    -------
    CorrectionResult
    """
    geometry = geometry or DisplayGeometry.prototype()
    if target not in TARGETS:
        raise DefectfixError(f"target must be one of {TARGETS}, got {target!r}")
    _check_fits(defects, geometry)
    timings = {}
    start = time.perf_counter()
    view = as_image(view, name="view")
    panel = resample_view(view, geometry, antialias=antialias)
    timings["resample"] = time.perf_counter() - start

    start = time.perf_counter()
    if projection is None:
        projection = build_projection(geometry, **(projection_options or {}))
    timings["projection"] = time.perf_counter() - start

    H, W = panel.shape[:2]
    mask = defects.fixed_mask
    values = defects.fixed_values
    defective = np.where(mask, values, panel).astype(np.float32)
    retina = {
        "ideal": ideal_retina(view, geometry, projection.sampling),
        "defect_free": projection.retina_image(panel),
        "defective": projection.retina_image(defective),
    }
    goal = retina["defect_free"] if target == "panel" else retina["ideal"]

    start = time.perf_counter()
    problem = solvers.Problem(
        projection.operator,
        goal.reshape(-1, 3),
        mask.reshape(H * W, 3),
        values.reshape(H * W, 3),
    )
    result = solvers.solve(problem, method=solver, x0=defective.reshape(H * W, 3),
                           max_iter=iterations, tol=tol, callback=callback,
                           **(solver_options or {}))
    timings["solve"] = time.perf_counter() - start
    corrected = np.asarray(result.x, dtype=np.float32).reshape(H, W, 3)
    retina["corrected"] = projection.retina_image(corrected)

    magnifier_clean, magnifier_defective = magnifier_view(view, defects)
    box = lit_region(projection)
    crop = {k: image[box] for k, image in retina.items()}
    metrics = {
        "target": target,
        "region": {"rows": [box[0].start, box[0].stop], "columns": [box[1].start, box[1].stop]},
        "against_panel": {k: compare(crop["defect_free"], crop[k]) for k in ("defective", "corrected")},
        "against_ideal": {k: compare(crop["ideal"], crop[k]) for k in ("defect_free", "defective", "corrected")},
        "magnifier": compare(magnifier_clean, magnifier_defective),
        "solver": {
            "method": solver,
            "iterations": int(result.iterations),
            "stop_reason": result.stop_reason,
            "seconds": timings["solve"],
            "kkt_residual": float(result.kkt_residual),
            "objective": float(result.objective),
        },
        "projection": {
            "rows": int(projection.matrix.shape[0]),
            "columns": int(projection.matrix.shape[1]),
            "nnz": int(projection.matrix.nnz),
            "retina_shape": list(projection.retina_shape),
            "build_seconds": projection.build_seconds,
            "from_cache": projection.from_cache,
        },
        "defects": {**defects.counts(), "iso_class": defects.classify().iso_class},
    }
    return CorrectionResult(corrected, panel, defective, retina, metrics, result, projection, timings)
