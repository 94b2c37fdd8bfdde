"""``defectfix bench defocus``: PSNR of simulated vs ideal defocused retinal images (Figure S.9).

Over a grid of virtual object distances d_o x accommodation distances d_a, the prototype's
retinal image (panel resampled with its virtual screen at d_o, P with the eye focused at d_a) is
compared with the ideal one (texture at d_o blurred by the pupil's defocus disk), averaged over
the bundled test images. Writes ``defocus.csv``, ``defocus.md`` and ``defocus.png``.
"""

from __future__ import annotations

import csv
import logging
import time
from pathlib import Path

import numpy as np

__all__ = ["run_defocus", "QUICK_DIOPTRES"]

log = logging.getLogger(__name__)

_FULL_DIOPTRES = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0)
QUICK_DIOPTRES = (0.5, 1.5, 3.0)


def run_defocus(out_dir: Path, *, dioptres=_FULL_DIOPTRES, images=None, retina_oversample=2.0,
                pupil_samples=64, progress=None) -> dict:
    """Compute the PSNR table and write CSV, Markdown and the heat map under ``out_dir``."""
    from ..defocus import ideal_defocused_retina
    from ..images import TEST_IMAGES, test_image
    from ..metrics import psnr
    from ..optics import DisplayGeometry
    from ..pipeline import lit_region
    from ..pupils import projection_for
    from ..resample import resample_view

    geometry = DisplayGeometry.prototype()
    images = tuple(images or TEST_IMAGES[:3])
    aspect = geometry.display_width_mm / geometry.display_height_mm
    views = {name: test_image(name, aspect=aspect) for name in images}
    distances_mm = [1000.0 / d for d in dioptres]
    start = time.perf_counter()
    projections = [projection_for(geometry, "center", accommodation_mm=d_a, retina_oversample=retina_oversample,
                                  pupil_samples=pupil_samples) for d_a in distances_mm]
    table = np.zeros((len(dioptres), len(dioptres)))  # [object, accommodation]
    rows = []
    for i, d_o in enumerate(distances_mm):
        screen = geometry.replace(screen_distance_mm=d_o)
        panels = {name: resample_view(view, screen) for name, view in views.items()}
        for j, (d_a, projection) in enumerate(zip(distances_mm, projections)):
            box = lit_region(projection)
            scores = {}
            for name, view in views.items():
                simulated = projection.retina_image(panels[name])
                ideal = ideal_defocused_retina(view, geometry, projection.sampling,
                                               object_mm=d_o, accommodation_mm=d_a)
                scores[name] = psnr(ideal[box], simulated[box])
            table[i, j] = float(np.mean(list(scores.values())))
            rows.append({"object_cm": d_o / 10, "object_D": dioptres[i], "accommodation_cm": d_a / 10,
                         "accommodation_D": dioptres[j], "psnr_db_mean": table[i, j],
                         **{f"psnr_db_{k}": v for k, v in scores.items()}})
        if progress:
            progress(i + 1, len(distances_mm))
    seconds = time.perf_counter() - start
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "defocus.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (out_dir / "defocus.md").write_text(_markdown(table, dioptres, images, geometry, seconds))
    _plot(table, dioptres, out_dir / "defocus.png")
    return {"table": table, "dioptres": list(dioptres), "rows": rows, "seconds": seconds}


def _markdown(table, dioptres, images, geometry, seconds) -> str:
    from ..defocus import comfort_zone_dioptres

    header = "| d_o \\ d_a | " + " | ".join(f"{1000 / d / 10:.1f} cm ({d:.1f} D)" for d in dioptres) + " |"
    lines = [
        "# Retinal defocus: PSNR (dB) of the simulated vs the ideal defocused retinal image",
        "",
        f"Prototype geometry, pupil {geometry.pupil_diameter_mm} mm, mean over images "
        f"{', '.join(images)}; rows: virtual object distance d_o, columns: accommodation "
        f"distance d_a. Natural viewing (d_a = d_o) is the diagonal; cells marked * lie outside "
        f"the zone of comfort (Shibata et al. 2011). Computed in {seconds:.0f} s by "
        "`defectfix bench defocus`.",
        "",
        header,
        "|" + "---|" * (len(dioptres) + 1),
    ]
    near, far = comfort_zone_dioptres(np.asarray(dioptres))
    for i, d_o in enumerate(dioptres):
        cells = []
        for j, d_a in enumerate(dioptres):
            outside = not (far[j] <= d_o <= near[j])
            mark = "**" if i == j else ""
            cells.append(f"{mark}{table[i, j]:.1f}{mark}{'*' if outside else ''}")
        lines.append(f"| {1000 / d_o / 10:.1f} cm ({d_o:.1f} D) | " + " | ".join(cells) + " |")
    diagonal = np.diag(table)
    inside, outside = [], []
    for i, d_o in enumerate(dioptres):
        for j in range(len(dioptres)):
            (outside if not (far[j] <= d_o <= near[j]) else inside).append(table[i, j])
    mean_in = float(np.mean(inside))
    mean_out = float(np.mean(outside)) if outside else float("nan")
    rises = bool(outside) and mean_out > mean_in
    lines += [
        "",
        "## Reading (compare the seed's description of Figure S.9)",
        "",
        f"- Natural viewing (diagonal): {diagonal.min():.1f} to {diagonal.max():.1f} dB. There the ideal "
        "image is sharp, so the error is the display's pixelization (its limited perceived "
        "resolution): the seed says the same of the black line in Figure S.9.",
        f"- Inside the zone of comfort: mean {mean_in:.1f} dB; outside: mean {mean_out:.1f} dB. "
        + ("PSNR rises outside the zone, as the seed describes: far from natural viewing the ideal "
           "image is strongly blurred, and blur is what the light field display reproduces well."
           if rises else
           "Unlike the seed's Figure S.9, PSNR does not rise outside the zone in this run."),
        "",
    ]
    return "\n".join(lines)


def _plot(table, dioptres, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..defocus import comfort_zone_dioptres

    d = np.asarray(dioptres)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), constrained_layout=True)
    for ax, unit in zip(axes, ("cm", "D")):
        step = d[1] - d[0] if d.size > 1 else 1.0
        extent = (d[0] - step / 2, d[-1] + step / 2, d[0] - step / 2, d[-1] + step / 2)
        image = ax.imshow(table.T, origin="lower", extent=extent, cmap="viridis", aspect="equal")
        ax.plot(d, d, "k--", lw=1.5, label="natural viewing")
        near, far = comfort_zone_dioptres(d)
        ax.plot(near, d, "w--", lw=1.2, label="zone of comfort (Shibata 2011)")
        ax.plot(far, d, "w--", lw=1.2)
        ax.set_xlim(extent[:2])
        ax.set_ylim(extent[2:])
        ticks = d
        ax.set_xticks(ticks)
        ax.set_yticks(ticks)
        if unit == "cm":
            labels = [f"{100 / t:.0f}" for t in ticks]
            ax.set_xticklabels(labels)
            ax.set_yticklabels(labels)
        ax.set_xlabel(f"virtual object distance d_o ({unit})")
        ax.set_ylabel(f"accommodation distance d_a ({unit})")
        fig.colorbar(image, ax=ax, label="PSNR (dB)")
    axes[0].set_title("PSNR, distances in cm (axes spaced in dioptres)")
    axes[1].set_title("PSNR, distances in dioptres")
    axes[1].legend(loc="upper left", fontsize=8, framealpha=0.6)
    fig.savefig(path, dpi=100)
    plt.close(fig)
