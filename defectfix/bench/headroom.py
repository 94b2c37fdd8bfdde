"""``defectfix bench headroom``: PSNR gain of the correction against the brightness headroom H.

Corrects the prototype panel with its content mapped into ``[0, 1 - H]``
(:func:`defectfix.headroom.correct_with_headroom`) for H = 0, 2, 5 and 10 %, at 10x and 100x the
ISO 13406-2 class IV densities, and reports the retinal PSNR of the uncorrected and corrected
panels against the (dimmed) defect-free panel, the gain, and the share of free sub-pixels the
solver drove to full brightness (where the box ``m <= 1`` binds). Writes ``headroom.csv``,
``headroom.md`` and ``headroom.png``.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np
import typer

__all__ = ["register", "run_headroom"]


def run_headroom(out_dir: Path, *, densities=(10.0, 100.0), headrooms=(0.0, 0.02, 0.05, 0.10), iterations: int = 30,
                 retina_oversample: float = 2.0, images=("astronaut", "coffee")) -> dict:
    """Run the sweep and write CSV, Markdown and a plot under ``out_dir``; returns the rows."""
    from ..defects import DefectMap
    from ..headroom import correct_with_headroom
    from ..images import test_image
    from ..optics import DisplayGeometry
    from ..pupils import projection_for
    from ..resample import resample_view

    geometry = DisplayGeometry.prototype()
    projection = projection_for(geometry, "center", retina_oversample=retina_oversample)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for image in images:
        view = test_image(image, aspect=geometry.display_width_mm / geometry.display_height_mm)
        panel = resample_view(view, geometry)
        for density in densities:
            defects = DefectMap.simulate(geometry.display_width_px, geometry.display_height_px,
                                         density_multiplier=density, seed=0)
            free = ~defects.fixed_mask
            for headroom in headrooms:
                start = time.perf_counter()
                result = correct_with_headroom(view, defects, geometry, headroom=headroom, projection=projection,
                                               iterations=iterations, panel=panel)
                seconds = time.perf_counter() - start
                against = result.metrics["against_panel"]
                rows.append({
                    "image": image, "density": f"{density:g}x class IV", "headroom_percent": 100 * headroom,
                    "peak_brightness_percent": 100 * (1 - headroom),
                    "psnr_db_uncorrected": against["defective"]["psnr_db"],
                    "psnr_db_corrected": against["corrected"]["psnr_db"],
                    "gain_db": against["corrected"]["psnr_db"] - against["defective"]["psnr_db"],
                    "ssim_corrected": against["corrected"]["ssim"],
                    "at_full_percent": 100 * float(np.mean(result.corrected_panel[free] >= 1.0 - 1e-6)),
                    "seconds": seconds,
                })
    with open(out_dir / "headroom.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (out_dir / "headroom.md").write_text(_markdown(rows, iterations, projection.retina_shape, retina_oversample))
    _plot(rows, out_dir / "headroom.png")
    return {"rows": rows}


def _recommendation(rows) -> list[str]:
    """The smallest H that captures most of the gain the largest H measured gives, per density."""
    lines = []
    for density in dict.fromkeys(r["density"] for r in rows):
        picked = [r for r in rows if r["density"] == density]
        by_h = {}
        for r in picked:
            by_h.setdefault(r["headroom_percent"], []).append(r["gain_db"])
        mean_gain = {h: float(np.mean(g)) for h, g in sorted(by_h.items())}
        base, top = mean_gain[min(mean_gain)], mean_gain[max(mean_gain)]
        extra = top - base
        choice = max(mean_gain)
        for h, gain in mean_gain.items():
            if extra <= 0 or gain - base >= 0.8 * extra:
                choice = h
                break
        steps = ", ".join(f"H = {h:g} %: {g:+.2f} dB" for h, g in mean_gain.items())
        lines.append(f"- {density} (mean gain over the images; {steps}): "
                     + (f"H = {choice:g} % gives {mean_gain[choice] - base:+.2f} dB of the "
                        f"{extra:+.2f} dB that {max(mean_gain):g} % adds over H = 0"
                        if extra > 0.05 else "headroom adds no measurable gain"))
    return lines


def _markdown(rows, iterations, retina_shape, oversample) -> str:
    quick = " --quick" if oversample < 2 else ""
    lines = [
        "# Brightness headroom: correction gain against H",
        "",
        f"Prototype, centred pupil, SART {iterations} iterations, retina {retina_shape[0]} x {retina_shape[1]} "
        f"({oversample:g}x the perceived resolution). Content mapped into [0, 1 - H] before correction "
        "(`defectfix.headroom.correct_with_headroom`); PSNR (dB) of the retinal image against the dimmed "
        "defect-free panel's, over the lit field; 'at full' is the share of free sub-pixels the correction drives "
        f"to 1 (where the box binds). `defectfix bench headroom{quick}`.",
        "",
        "| image | density | H | peak | uncorrected | corrected | gain | SSIM corrected | at full | solve (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['image']} | {r['density']} | {r['headroom_percent']:g} % | "
                     f"{r['peak_brightness_percent']:g} % | {r['psnr_db_uncorrected']:.2f} | "
                     f"{r['psnr_db_corrected']:.2f} | {r['gain_db']:+.2f} | {r['ssim_corrected']:.4f} | "
                     f"{r['at_full_percent']:.2f} % | {r['seconds']:.1f} |")
    lines += ["", "## Recommendation", "", *_recommendation(rows), ""]
    return "\n".join(lines)


def _plot(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    for key in dict.fromkeys((r["image"], r["density"]) for r in rows):
        picked = [r for r in rows if (r["image"], r["density"]) == key]
        ax.plot([r["headroom_percent"] for r in picked], [r["gain_db"] for r in picked], "o-",
                label=f"{key[0]}, {key[1]}")
    ax.set_xlabel("headroom H (% of full brightness given up)")
    ax.set_ylabel("PSNR gain over uncorrected (dB)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def register(bench_app: typer.Typer) -> None:
    @bench_app.command("headroom")
    def headroom(
        quick: bool = typer.Option(False, "--quick", help="One image, 1x retina, 15 iterations (about a minute)."),
        out: Path = typer.Option(None, "--out", help="Output directory (default benchmarks/results)."),
    ):
        """PSNR gain of the correction against the brightness headroom H (0, 2, 5, 10 %)."""
        from . import results_dir

        out_dir = out or results_dir()
        kwargs = {"images": ("astronaut",), "retina_oversample": 1.0, "iterations": 15} if quick else {}
        run_headroom(out_dir, **kwargs)
        typer.echo((Path(out_dir) / "headroom.md").read_text())
