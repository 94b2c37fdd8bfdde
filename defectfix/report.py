"""Writing a correction's outputs: panel files, metrics JSON, side-by-side figure, text table."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .images import save_png16

__all__ = ["write_correction", "save_retina_figure", "summary_rows", "json_safe"]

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


def save_retina_figure(result, path, *, title: str | None = None) -> None:
    """Side-by-side PNG of the four retinal images with their PSNR against the defect-free panel.

    Parameters
    ----------
    result : CorrectionResult or RetinalMetrics
        A correction (its centre pupil is drawn) or one pupil's metrics with their images.
    path : path
    title : str, optional
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Fixed panel positions: a constrained layout measured every hidden axis's ticks and cost
    # more than the drawing (about 0.5 s of 0.8 s per figure).
    fig = plt.figure(figsize=(16, 3.2))
    top = 0.78 if title else 0.84  # room for the two-line titles (and the suptitle)
    axes = [fig.add_axes((0.0025 + 0.25 * i, 0.01, 0.245, top - 0.01)) for i in range(4)]
    seen = getattr(result, "retinal_metrics", None) or result
    against = seen.against_panel
    scores = {"defective": against.defective, "corrected": against.corrected}
    for ax, key in zip(axes, _RETINA_TITLES):
        ax.imshow(np.clip(seen.retina[key], 0, 1))
        label = _RETINA_TITLES[key]
        if key in scores:
            label += f"\n{scores[key].psnr_db:.2f} dB vs defect-free"
        ax.set_title(label, fontsize=10)
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_correction(result, out_dir, *, title: str | None = None, figure: bool = True) -> dict:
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
        save_retina_figure(result, paths["retina_png"], title=title)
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
