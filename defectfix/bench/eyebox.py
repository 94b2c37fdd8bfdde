"""``defectfix bench eyebox``: single-pupil vs eye-box-robust vs localized correction.

For each defect density, corrects the prototype panel three ways (the seed's single centred
pupil; P stacked over a pupil grid; single pupil with variables only near the defects) and
evaluates every result, and the uncorrected panel, on a finer grid of pupil positions than the
one solved for. Writes ``eyebox.csv``, ``eyebox.md`` and one heat map PNG per density.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

__all__ = ["run_eyebox"]


def run_eyebox(out_dir: Path, *, densities=("III", 10.0, 100.0), solve_pupils=9, eval_pupils=36,
               iterations=30, localize_radius_ei=1.0, retina_oversample=2.0, image="astronaut") -> dict:
    """Run the comparison and write CSV, Markdown and heat maps under ``out_dir``."""
    from ..defects import DefectMap
    from ..eyebox import eyebox_psnr, plot_eyebox_psnr
    from ..images import test_image
    from ..optics import DisplayGeometry
    from ..pipeline import correct_panel
    from ..spec import CorrectionSpec, StoppingRule
    from ..pupils import projection_for

    geometry = DisplayGeometry.prototype()
    view = test_image(image, aspect=geometry.display_width_mm / geometry.display_height_mm)
    options = {"retina_oversample": retina_oversample}
    single_P = projection_for(geometry, "center", **options)
    stacked_P = projection_for(geometry, solve_pupils, **options)
    eval_P = projection_for(geometry, eval_pupils, **options)  # stacked: eval_pupils > 1
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for density in densities:
        label = f"class {density}" if isinstance(density, str) else f"{density:g}x class IV"
        kwargs = {"iso_class": density} if isinstance(density, str) else {"density_multiplier": density}
        defects = DefectMap.simulate(geometry.display_width_px, geometry.display_height_px, seed=0, **kwargs)
        methods = {
            "single pupil (seed)": (single_P, {}),
            f"eye-box robust ({solve_pupils} pupils)": (stacked_P, {}),
            f"localized (r = {localize_radius_ei:g} EI)": (single_P, {"localize_radius_ei": localize_radius_ei}),
        }
        panels, seconds, free = {}, {}, {}
        reference = None
        for name, (projection, fields) in methods.items():
            start = time.perf_counter()
            spec = CorrectionSpec(solver="sart", stop=StoppingRule.fixed(iterations), **fields)
            result = correct_panel(view, defects, geometry, spec, projection=projection)
            seconds[name] = time.perf_counter() - start
            free[name] = result.metrics["solver"]["free_pixels"]
            panels[name] = result.corrected_panel
            reference = result.panel
            panels.setdefault("uncorrected", result.defective_panel)
        ordered = {"uncorrected": panels.pop("uncorrected"), **panels}
        scores = eyebox_psnr(ordered, reference, eval_P)
        slug = label.replace(" ", "_").replace(".", "p")
        plot_eyebox_psnr(scores, eval_P.pupil_offsets_mm, out_dir / f"eyebox_{slug}.png",
                         title=f"PSNR over {eval_pupils} pupil positions, {label}")
        distances = np.hypot(*eval_P.pupil_offsets_mm.T)
        nearest = int(np.argmin(distances))
        for name, values in scores.items():
            rows.append({
                "density": label, "method": name, "solve_seconds": seconds.get(name, 0.0),
                "free_pixels_percent": 100.0 * free.get(name, 0) / reference[..., 0].size,
                "nearest_centre_offset_mm": float(distances[nearest]),
                "psnr_db_centre": float(values[nearest]),
                "psnr_db_worst": float(values.min()), "psnr_db_mean": float(values.mean()),
                "psnr_db_best": float(values.max()),
            })
    with open(out_dir / "eyebox.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (out_dir / "eyebox.md").write_text(_markdown(rows, solve_pupils, eval_pupils, iterations, image))
    return {"rows": rows}


def _markdown(rows, solve_pupils, eval_pupils, iterations, image) -> str:
    lines = [
        "# Eye-box evaluation: single-pupil vs eye-box-robust vs localized correction",
        "",
        f"Prototype, image '{image}', SART {iterations} iterations. Solved for the centred pupil "
        f"(single, localized) or a grid of {solve_pupils} pupils (robust); evaluated on a grid of "
        f"{eval_pupils} pupil positions over the eye box. PSNR (dB) of the retinal image against "
        "the defect-free panel's, over each pupil's fully lit field. `defectfix bench eyebox`.",
        "",
        f"'near centre' is the evaluated position nearest the eye-box centre, "
        f"{rows[0]['nearest_centre_offset_mm']:.2f} mm from it.",
        "",
        "| density | method | solve (s) | free pixels | near centre | worst | mean | best |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        solve = f"{r['solve_seconds']:.1f}" if r["method"] != "uncorrected" else "-"
        freep = f"{r['free_pixels_percent']:.0f} %" if r["method"] != "uncorrected" else "-"
        lines.append(f"| {r['density']} | {r['method']} | {solve} | {freep} | {r['psnr_db_centre']:.2f} | "
                     f"{r['psnr_db_worst']:.2f} | {r['psnr_db_mean']:.2f} | {r['psnr_db_best']:.2f} |")
    lines += ["", "## Worst pupil position against the uncorrected panel", ""]
    by_density = {}
    for r in rows:
        by_density.setdefault(r["density"], {})[r["method"]] = r["psnr_db_worst"]
    for density, methods in by_density.items():
        base = methods["uncorrected"]
        parts = [f"{name}: {value - base:+.2f} dB" for name, value in methods.items() if name != "uncorrected"]
        lines.append(f"- {density} (uncorrected worst {base:.2f} dB): " + "; ".join(parts))
    lines.append("")
    return "\n".join(lines)
