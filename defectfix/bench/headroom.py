"""``defectfix bench headroom``: PSNR gain of the correction against the brightness headroom H.

Corrects the prototype panel with its content mapped into ``[0, 1 - H]``
(``CorrectionSpec(headroom=H)``) for H = 0, 2, 5 and 10 %, at 10x and 100x the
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

__all__ = ["run_headroom"]

# Smallest improvement of the gain (dB) worth giving up brightness for.
_WORTH_DB = 0.25


def run_headroom(out_dir: Path, *, densities=(10.0, 100.0), headrooms=(0.0, 0.02, 0.05, 0.10), iterations: int = 30,
                 retina_oversample: float = 2.0, images=("astronaut", "coffee")) -> dict:
    """Run the sweep and write CSV, Markdown and a plot under ``out_dir``; returns the rows."""
    from ..defects import DefectMap
    from ..pipeline import correct_panel
    from ..spec import CorrectionSpec, StoppingRule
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
                spec = CorrectionSpec(solver="sart", stop=StoppingRule.fixed(iterations), headroom=headroom)
                result = correct_panel(view, defects, geometry, spec, projection=projection, panel=panel)
                seconds = time.perf_counter() - start
                against = result.metrics["against_panel"]
                rows.append({
                    "image": image, "density": f"{density:g}x class IV", "headroom_percent": 100 * headroom,
                    "peak_brightness_percent": 100 * (1 - headroom),
                    "psnr_db_uncorrected": against["defective"]["psnr_db"],
                    "psnr_db_corrected": against["corrected"]["psnr_db"],
                    "gain_db": against["corrected"]["psnr_db"] - against["defective"]["psnr_db"],
                    "ssim_corrected": against["corrected"]["ssim"],
                    **_bound_shares(result.corrected_panel, result.panel, free),
                    "seconds": seconds,
                })
    with open(out_dir / "headroom.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (out_dir / "headroom.md").write_text(_markdown(rows, iterations, projection.retina_shape, retina_oversample))
    _plot(rows, out_dir / "headroom.png")
    return {"rows": rows}


def _bound_shares(corrected, m0, free) -> dict:
    """Of the free sub-pixels the correction changed, the shares (%) it left at 1 and at 0."""
    changed = free & (np.abs(corrected - m0) > 1e-3)
    count = max(1, int(changed.sum()))
    return {"changed_percent": 100 * float(changed.sum()) / max(1, int(free.sum())),
            "at_full_percent": 100 * float(np.sum(changed & (corrected >= 1.0 - 1e-6))) / count,
            "at_zero_percent": 100 * float(np.sum(changed & (corrected <= 1e-6))) / count}


def _recommendation(rows) -> list[str]:
    """Per density: the headroom with the largest mean gain over the images, and whether it pays.

    A headroom pays when it adds at least ``_WORTH_DB`` to the gain of H = 0; then the smallest H
    within 0.05 dB of the best gain is named (brightness is the price), else the H of the best
    gain, with that gain.
    """
    lines = []
    for density in dict.fromkeys(r["density"] for r in rows):
        by_h = {}
        picked = [r for r in rows if r["density"] == density]
        for r in picked:
            by_h.setdefault(r["headroom_percent"], []).append(r["gain_db"])
        at_h0 = [r for r in picked if r["headroom_percent"] == min(by_h)]
        top = float(np.mean([r["at_full_percent"] for r in at_h0]))
        bottom = float(np.mean([r["at_zero_percent"] for r in at_h0]))
        mean_gain = {h: float(np.mean(g)) for h, g in sorted(by_h.items())}
        base = mean_gain[min(mean_gain)]
        best = max(mean_gain.values())
        choice = min(h for h, g in mean_gain.items() if g >= best - 0.05)
        steps = ", ".join(f"H = {h:g} %: {g:+.2f} dB" for h, g in mean_gain.items())
        largest = max(mean_gain)
        if best - base >= _WORTH_DB:
            verdict = f"H = {choice:g} % adds {mean_gain[choice] - base:+.2f} dB for {choice:g} % of peak brightness"
        else:  # name the headroom that gained most, with its own gain
            choice = max(mean_gain, key=mean_gain.get)
            verdict = (f"no headroom adds {_WORTH_DB:g} dB or more (the most: {best - base:+.2f} dB, at H = {choice:g} %): "
                       "keep H = 0, full brightness")
        if choice < largest and mean_gain[largest] < mean_gain[choice]:
            verdict += (f"; beyond H = {choice:g} % the gain falls ({mean_gain[largest] - base:+.2f} dB at "
                        f"{largest:g} %), likely because hot sub-pixels stand out more on dimmed content (the share "
                        "left at 0 rises with H)")
        verdict += (f"; at H = 0 the correction leaves {top:.2f} % of the sub-pixels it moves at 1 (the bound "
                    f"headroom relaxes) and {bottom:.2f} % at 0")
        lines.append(f"- {density} (mean gain over the images; {steps}): {verdict}")
    return lines


def _markdown(rows, iterations, retina_shape, oversample) -> str:
    quick = " --quick" if oversample < 2 else ""
    lines = [
        "# Brightness headroom: correction gain against H",
        "",
        f"Prototype, centred pupil, SART {iterations} iterations, retina {retina_shape[0]} x {retina_shape[1]} "
        f"({oversample:g}x the perceived resolution). Content mapped into [0, 1 - H] before correction "
        "(`CorrectionSpec(headroom=H)`); PSNR (dB) of the retinal image against the dimmed "
        "defect-free panel's, over the lit field; 'changed' is the share of free sub-pixels the correction moves "
        "(by more than 1e-3), 'at full' / 'at zero' the shares of those it leaves at 1 / at 0 (where the box "
        f"binds). `defectfix bench headroom{quick}`.",
        "",
        "| image | density | H | peak | uncorrected | corrected | gain | SSIM corrected | changed | at full | at zero "
        "| solve (s) |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['image']} | {r['density']} | {r['headroom_percent']:g} % | "
                     f"{r['peak_brightness_percent']:g} % | {r['psnr_db_uncorrected']:.2f} | "
                     f"{r['psnr_db_corrected']:.2f} | {r['gain_db']:+.2f} | {r['ssim_corrected']:.4f} | "
                     f"{r['changed_percent']:.1f} % | {r['at_full_percent']:.2f} % | {r['at_zero_percent']:.2f} % | "
                     f"{r['seconds']:.1f} |")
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
