"""Writing a correction's outputs: panel files, metrics JSON, side-by-side figure, text table."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .images import save_png16

__all__ = ["write_correction", "save_retina_figure", "native_dpi", "summary_rows", "json_safe"]

_RETINA_TITLES = {
    "ideal": "ideal retina",
    "defect_free": "defect-free panel",
    "defective": "defective, uncorrected",
    "corrected": "corrected",
}


def json_safe(value):
    """Plain JSON data: non-finite floats (PSNR of identical images is inf) become None, NumPy
    scalars Python numbers, metric records (:mod:`defectfix.metrics`) their ``to_dict()``."""
    if hasattr(value, "to_dict") and isinstance(value, Mapping):
        value = value.to_dict()
    if isinstance(value, Mapping):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


#: The retina figure's size (inches) and the width of each of its four panels (a fraction of it).
_FIGURE_SIZE_IN = (16.0, 3.2)
_PANEL_WIDTH = 0.245


def native_dpi(result) -> float:
    """The dpi at which :func:`save_retina_figure` draws each retinal image pixel for pixel.

    A retinal image is much smaller than the default figure's panels (294 px wide for the
    prototype against 431 px at 110 dpi): at this dpi nothing is interpolated and the file holds
    no more pixels than the images, which a batch's report figures use (about half the time).
    """
    seen = getattr(result, "retinal_metrics", None) or result
    width = seen.retina["ideal"].shape[1]
    return width / (_PANEL_WIDTH * _FIGURE_SIZE_IN[0])


def save_retina_figure(result, path, *, title: str | None = None, dpi: float | str = 110,
                       target: str | None = None) -> None:
    """Side-by-side PNG of the four retinal images with their PSNR against the defect-free panel
    (and, for a correction that aimed at the ideal retina, against the ideal one first).

    Parameters
    ----------
    result : CorrectionResult or RetinalMetrics
        A correction (its centre pupil is drawn) or one pupil's metrics with their images.
    path : path
    title : str, optional
    dpi : float or 'native'
        Resolution of the 16 x 3.2 inch figure; 'native' (:func:`native_dpi`) draws the images
        pixel for pixel (what a batch draws).
    target : {'panel', 'ideal'}, optional
        What the correction aimed at (default: a correction's own ``metrics['target']``, else
        'panel'). With 'ideal' the labels lead with the PSNR against the ideal retina, the one
        the solve improved.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # A bare Figure on the Agg canvas: no pyplot (its import and global figure manager cost a
    # worker ~0.3 s before its first figure). Fixed panel positions, and the labels as figure
    # text rather than axes titles: a constrained layout, and an axes title's placement, measure
    # every hidden axis's ticks, which cost more than the drawing.
    seen = getattr(result, "retinal_metrics", None) or result
    target = target or getattr(result, "metrics", {}).get("target", "panel")
    dpi = native_dpi(seen) if dpi == "native" else float(dpi)
    fig = Figure(figsize=_FIGURE_SIZE_IN)
    FigureCanvasAgg(fig)
    top = (0.78 if title else 0.84) - (0.07 if target == "ideal" else 0.0)  # room for the labels
    against = seen.against_panel
    scores = {"defective": against.defective, "corrected": against.corrected}
    ideal = seen.against_ideal
    ideal_scores = {"defect_free": ideal.defect_free, "defective": ideal.defective, "corrected": ideal.corrected}
    for i, key in enumerate(_RETINA_TITLES):
        left = 0.0025 + 0.25 * i
        ax = fig.add_axes((left, 0.01, _PANEL_WIDTH, top - 0.01))
        ax.imshow(np.clip(seen.retina[key], 0, 1))
        ax.set_axis_off()
        label = _RETINA_TITLES[key]
        if target == "ideal" and key in ideal_scores:
            label += f"\n{ideal_scores[key].psnr_db:.2f} dB vs ideal (the target)"
        if key in scores:
            label += f"\n{scores[key].psnr_db:.2f} dB vs defect-free"
        fig.text(left + _PANEL_WIDTH / 2, top + 0.02, label, ha="center", va="bottom", fontsize=10)
    if title:
        fig.suptitle(title)
    # zlib level 1: the same pixels (PNG is lossless) in about a third of level 6's time
    fig.savefig(path, dpi=dpi, pil_kwargs={"compress_level": 1})


def write_correction(result, out_dir, *, title: str | None = None, figure: bool = True,
                     dpi: float | str = 110) -> dict:
    """Write corrected.png (16-bit RGB), corrected.npy, metrics.json and retina.png to ``out_dir``.

    Parameters
    ----------
    result : CorrectionResult
    out_dir : path
        Created if missing.
    title : str, optional
        The figure's title.
    figure : bool
        Draw retina.png (:func:`save_retina_figure`). A matplotlib figure costs more than the
        rest of the files together, so a batch draws it only on request (``--figures``) and for
        the panels its report shows; ``defectfix correct`` and ``demo`` always draw it.
    dpi : float or 'native'
        The figure's resolution (:func:`save_retina_figure`).

    Returns
    -------
    dict of str to Path
        The paths written, by role ('corrected_png', 'corrected_npy', 'metrics' and, with
        ``figure``, 'retina_png').
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "corrected_png": out / "corrected.png",
        "corrected_npy": out / "corrected.npy",
        "metrics": out / "metrics.json",
    }
    save_png16(paths["corrected_png"], result.corrected_panel)
    np.save(paths["corrected_npy"], np.asarray(result.corrected_panel, dtype=np.float32))
    paths["metrics"].write_text(json.dumps(json_safe(result.metrics), indent=2) + "\n")
    if figure:
        paths["retina_png"] = out / "retina.png"
        save_retina_figure(result, paths["retina_png"], title=title, dpi=dpi)
    return paths


def summary_rows(result) -> list[tuple[str, str, str]]:
    """(image, PSNR / SSIM vs defect-free panel, PSNR / SSIM vs ideal) rows of a
    :class:`~defectfix.pipeline.CorrectionResult` for the demo's table (the centre pupil)."""
    panel, ideal = result.retinal_metrics.against_panel, result.retinal_metrics.against_ideal

    def fmt(quality):
        return "-" if quality is None else f"{quality.psnr_db:.2f} dB / {quality.ssim:.4f}"

    return [
        ("defect-free panel", "(reference)", fmt(ideal.defect_free)),
        ("defective, uncorrected", fmt(panel.defective), fmt(ideal.defective)),
        ("corrected", fmt(panel.corrected), fmt(ideal.corrected)),
        ("conventional magnifier HMD", fmt(result.magnifier_metrics), "-"),
    ]
