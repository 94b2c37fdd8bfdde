"""The certified default against a long reference and the pre-certificate default (SART 30).

For every bundled image, density (ISO class IV, 10x and 100x its densities) and pupil set (the
eye-box centre, a 3 x 3 eye box; 25 pupils once): the default ``correct_panel`` (POGM until its
PSNR is proven within 0.1 dB of the optimum's or its retina within 0.1/255 RMS of the
optimum's), then a long warm-started run of the same problem (the reference, with its own proven
bound), then SART for exactly 30 iterations (the default before the certificate). Written:
``certified.csv``, ``certified.md`` and ``certified.png`` (time per case; proven against true
distance).

The true distance of a correction is ``f - f_ref`` (``f_ref`` the reference's objective, itself
proven within ``f_ref - lower_ref`` of the optimum): the certificate lies if the proven gap is
below it, and its tightness is the proven gap over it.
"""

from __future__ import annotations

import csv
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np

__all__ = ["run_certified"]

_COLUMNS = ("image", "density", "pupils", "solver", "iterations", "stopped_by", "certified", "seconds",
            "solve_s", "psnr_db", "within_db", "rms_levels", "true_within_db", "true_rms_levels",
            "bound_over_true", "lies", "reference_iterations", "reference_within_db", "load_1min")


def _label(density) -> str:
    return f"class {density}" if isinstance(density, str) else f"{density:g}x IV"


def _reference(result, defects, iterations: int):
    """A long pg run from the correction's panel on its problem: (objective, proven lower bound,
    iterations)."""
    import solvers

    from ..pipeline import lit_operator

    lit = lit_operator(result.projection)
    n = result.panel.shape[0] * result.panel.shape[1]
    problem = solvers.Problem(lit.operator, lit.operator.matrix @ result.panel.reshape(n, 3),
                              defects.fixed_mask.reshape(n, 3), defects.fixed_values.reshape(n, 3))
    long = solvers.solve(problem, method="pg", x0=result.corrected_panel.reshape(n, 3), max_iter=iterations,
                         tol=0, gap_rtol=1e-7)
    return long.objective, long.info["certificate"]["lower_bound"], long.iterations, lit.weighted_entries


def _row(image, density, pupils, result, seconds, reference, entries) -> dict:
    c, solve = result.metrics["certificate"], result.metrics["solver"]
    f_ref, lower_ref, ref_iterations = reference
    f = c["objective"]
    true_gap = max(f - f_ref, 0.0)
    proven = f - c["lower_bound"]
    return {
        "image": image, "density": _label(density), "pupils": pupils, "solver": solve["method"],
        "iterations": solve["iterations"], "stopped_by": c["stopped_by"], "certified": c["certified"],
        "seconds": seconds, "solve_s": solve["seconds"],
        "psnr_db": result.metrics["against_panel"]["corrected"]["psnr_db"],
        "within_db": c["within_db"], "rms_levels": c["rms_levels"],
        "true_within_db": 10 * math.log10(f / f_ref) if f_ref > 0 else 0.0,
        "true_rms_levels": 255 * math.sqrt(2 * true_gap / entries),
        "bound_over_true": proven / true_gap if true_gap > 0 else None,
        "lies": bool(proven < (f - f_ref) * (1 - 1e-6) - 1e-12),
        "reference_iterations": ref_iterations,
        "reference_within_db": 10 * math.log10(f_ref / lower_ref) if lower_ref > 0 else None,
        "load_1min": os.getloadavg()[0],
    }


#: The pre-certificate default, timed in a checkout from before the spec (its own API): SART
#: for 30 iterations on every row of P, per image, the fastest of three calls after a warm-up.
_BASELINE_SCRIPT = """
import json, sys, time
import defectfix
from defectfix.images import test_image
from defectfix.pipeline import correct_panel
from defectfix.pupils import projection_for
from defectfix.resample import resample_view
geometry = defectfix.DisplayGeometry.prototype()
out, projections = [], {}
for image, density, pupils, seed in json.loads(sys.argv[1]):
    if pupils not in projections:
        projections[pupils] = projection_for(geometry, pupils)
    projection = projections[pupils]
    kwargs = {"iso_class": density} if isinstance(density, str) else {"density_multiplier": density}
    defects = defectfix.DefectMap.simulate(1280, 720, seed=seed, **kwargs)
    view = test_image(image, aspect=16 / 9)
    panel = resample_view(view, geometry)
    correct_panel(view, defects, geometry, projection=projection, panel=panel, iterations=30)
    times = []
    for _ in range(3):
        start = time.perf_counter()
        result = correct_panel(view, defects, geometry, projection=projection, panel=panel, iterations=30)
        times.append(time.perf_counter() - start)
    out.append({"seconds": min(times), "psnr_db": result.metrics["against_panel"]["corrected"]["psnr_db"]})
print(json.dumps(out))
"""


def _baseline(tree, cases, seed: int) -> list[dict]:
    """:data:`_BASELINE_SCRIPT` on ``cases`` with ``tree`` (a checkout of an earlier commit whose
    native kernels are built) first on the path, in a subprocess."""
    import json
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(Path(tree).resolve())}
    payload = json.dumps([[i, d, p, seed] for i, d, p in cases])
    # run from the tree, so that neither the working directory nor an editable install of this
    # checkout comes first on the path
    proc = subprocess.run([sys.executable, "-c", _BASELINE_SCRIPT, payload], capture_output=True, text=True,
                          env=env, cwd=str(Path(tree).resolve()), timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"the baseline in {tree} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_certified(out_dir: Path, *, images=None, densities=("IV", 10.0, 100.0), pupils=("center", "grid:3x3"),
                  extra=(("astronaut", 10.0, "grid:5x5"),), reference_iterations=None, seed: int = 5,
                  baseline_tree=None, progress=None) -> list[dict]:
    """Run the benchmark and write ``certified.csv``, ``.md`` and ``.png`` under ``out_dir``.

    Parameters
    ----------
    images : sequence of str, optional
        Bundled test images (default all).
    densities : sequence of str or float
        ISO classes ('IV') or multiples of the class IV densities.
    pupils : sequence of str
        Pupil specs solved for (each case is every image x density x pupil spec).
    extra : sequence of (image, density, pupils)
        Further single cases (default one 25-pupil eye box).
    reference_iterations : dict, optional
        Iterations of the reference per pupil count (default 1500 for one pupil, 400 for more).
    baseline_tree : path, optional
        A checkout from before the correction spec (its native kernels built): every case is
        also timed there with that tree's default (SART 30 on every row of P), as the row
        'main before the spec'.
    """
    from ..defects import DefectMap
    from ..images import TEST_IMAGES, test_image
    from ..optics import DisplayGeometry
    from ..pipeline import correct_panel
    from ..pupils import projection_for
    from ..resample import resample_view
    from ..spec import CorrectionSpec, StoppingRule

    geometry = DisplayGeometry.prototype()
    aspect = geometry.display_width_mm / geometry.display_height_mm
    images = tuple(images or TEST_IMAGES)
    reference_iterations = reference_iterations or {1: 1500}
    cases = [(i, d, p) for p in pupils for d in densities for i in images] + list(extra)
    default, sart30 = CorrectionSpec(), CorrectionSpec(solver="sart", stop=StoppingRule.fixed(30))
    rows, projections, views = [], {}, {}
    for image, density, pupil_spec in cases:
        if progress:
            progress(f"{image}, {_label(density)}, {pupil_spec}")
        if pupil_spec not in projections:
            projections[pupil_spec] = projection_for(geometry, pupil_spec)
        projection = projections[pupil_spec]
        if image not in views:
            view = test_image(image, aspect=aspect)
            views[image] = (view, resample_view(view, geometry))
        view, panel = views[image]
        kwargs = {"iso_class": density} if isinstance(density, str) else {"density_multiplier": density}
        defects = DefectMap.simulate(geometry.display_width_px, geometry.display_height_px, seed=seed, **kwargs)
        for spec in (default, sart30):
            correct_panel(view, defects, geometry, spec.replace(pupils=pupil_spec), projection=projection,
                          panel=panel)  # warm: operators, plans, the view's references
        timed = {}
        for name, spec in (("default", default), ("sart30", sart30)):
            start = time.perf_counter()
            result = correct_panel(view, defects, geometry, spec.replace(pupils=pupil_spec), projection=projection,
                                   panel=panel)
            timed[name] = (result, time.perf_counter() - start)
        count = len(getattr(projection, "blocks", [projection]))
        reference = _reference(timed["default"][0], defects, reference_iterations.get(count, 400))
        f_ref, lower_ref, ref_its, entries = reference
        for name in ("default", "sart30"):
            result, seconds = timed[name]
            row = _row(image, density, pupil_spec, result, seconds, (f_ref, lower_ref, ref_its), entries)
            rows.append({**row, "solver": "default (pg, certified)" if name == "default" else "sart, 30 (fixed)"})
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write(rows, out_dir)  # before the baseline: a failing one loses nothing measured here
    if baseline_tree is not None:
        if progress:
            progress(f"the same cases on {baseline_tree}")
        for (image, density, pupil_spec), before in zip(cases, _baseline(baseline_tree, cases, seed)):
            rows.append({"image": image, "density": _label(density), "pupils": pupil_spec,
                         "solver": "main before the spec (sart 30, all rows)", "iterations": 30,
                         "stopped_by": "iteration cap", "certified": False, "seconds": before["seconds"],
                         "psnr_db": before["psnr_db"], "lies": False, "load_1min": os.getloadavg()[0]})
        _write(rows, out_dir)
    return rows


def _write(rows, out_dir: Path) -> None:
    _write_csv(rows, out_dir / "certified.csv")
    (out_dir / "certified.md").write_text(_markdown(rows))
    _plot(rows, out_dir / "certified.png")


def _fmt(value, digits=3) -> str:
    from ..batch.report import format_value

    return format_value(value, digits) or "-"


def _write_csv(rows, path) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=_COLUMNS, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in _COLUMNS})


def _median(values):
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def _markdown(rows) -> str:
    default = [r for r in rows if r["solver"].startswith("default")]
    sart = [r for r in rows if r["solver"].startswith("sart")]
    before = [r for r in rows if r["solver"].startswith("main before")]
    lies = sum(r["lies"] for r in default + sart)
    one = [r for r in default if r["pupils"] == "center" and r["density"] == "10x IV"]
    one_sart = [r for r in sart if r["pupils"] == "center" and r["density"] == "10x IV"]
    loads = [r["load_1min"] for r in rows]
    lines = [
        "# Certified correction",
        "",
        "`defectfix bench certified` (or `python benchmarks/certified.py`): the prototype, default retina, "
        "seed 5. *default*: `correct_panel` with every default (pg, POGM, stopped when its PSNR is proven "
        "within 0.1 dB of the optimum's or its retina within 0.1/255 RMS of the optimum's; cap 500). "
        "*sart, 30*: exactly 30 SART iterations, the default before the certificate (on the same lit "
        "rows). *true*: the distance from a long warm-started pg run of the same problem (the reference, "
        "proven within *ref. within* of the optimum itself). *bound / true*: the proven gap over the true "
        "gap of the objective (>= 1 always; 1 is exact). Seconds: the whole `correct_panel` call after one "
        "warm-up (P, operators and the view's references kept), load average "
        f"{min(loads):.1f}-{max(loads):.1f} on 2 cores.",
        "",
        f"**The certificate never lies:** {lies} of {len(default) + len(sart)} corrections have a proven "
        "gap below the true one.",
    ]
    if one and one_sart:
        lines += ["", f"1 pupil, 10x class IV, median over the {len(one)} images: default "
                      f"{_median([r['seconds'] for r in one]):.3f} s ({_median([r['iterations'] for r in one]):.0f} "
                      f"iterations, proven within {_median([r['within_db'] for r in one]):.3f} dB), SART 30 "
                      f"{_median([r['seconds'] for r in one_sart]):.3f} s (truly "
                      f"{_median([r['true_within_db'] for r in one_sart]):.3f} dB from the optimum); "
                      f"ratio {_median([r['seconds'] for r in one]) / _median([r['seconds'] for r in one_sart]):.2f}."]
    one_before = [r for r in before if r["pupils"] == "center" and r["density"] == "10x IV"]
    if one and one_before:
        lines += ["", f"Against main before the spec (SART 30 on every row of P, the same cases, this run): default "
                      f"{_median([r['seconds'] for r in one]):.3f} s, before "
                      f"{_median([r['seconds'] for r in one_before]):.3f} s (ratio "
                      f"{_median([r['seconds'] for r in one]) / _median([r['seconds'] for r in one_before]):.2f}); "
                      f"PSNR before {_median([r['psnr_db'] for r in one_before]):.2f} dB, default "
                      f"{_median([r['psnr_db'] for r in one]):.2f} dB (medians)."]
    for spec_pupils in sorted({r["pupils"] for r in default} - {"center"}):
        group = [r for r in default if r["pupils"] == spec_pupils]
        lines += ["", f"{spec_pupils}: default median {_median([r['seconds'] for r in group]):.2f} s, max "
                      f"{max(r['seconds'] for r in group):.2f} s; {sum(r['certified'] for r in group)} of {len(group)} "
                      f"proven at the goal, the rest stopped by {', '.join(sorted({r['stopped_by'] for r in group if not r['certified']})) or '-'}."]
    lines += ["", "| image | density | pupils | solver | iterations | stopped by | s | PSNR dB | proven within dB "
                  "| proven RMS /255 | true dB | true RMS /255 | bound / true | ref. within dB |",
              "|---|---|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        g = r.get
        lines.append(f"| {r['image']} | {r['density']} | {r['pupils']} | {r['solver']} | {r['iterations']} | "
                     f"{r['stopped_by']} | {_fmt(r['seconds'], 3)} | {_fmt(r['psnr_db'], 2)} | "
                     f"{_fmt(g('within_db'), 4)} | {_fmt(g('rms_levels'), 3)} | {_fmt(g('true_within_db'), 4)} | "
                     f"{_fmt(g('true_rms_levels'), 3)} | {_fmt(g('bound_over_true'), 1)} | "
                     f"{_fmt(g('reference_within_db'), 4)} |")
    return "\n".join(lines) + "\n"


def _plot(rows, path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.5))
    FigureCanvasAgg(fig)
    left, right = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    default = [r for r in rows if r["solver"].startswith("default")]
    sart = [r for r in rows if r["solver"].startswith("sart")]
    before = [r for r in rows if r["solver"].startswith("main before")]
    labels = [f"{r['image'][:5]} {r['density']} {r['pupils'].replace('grid:', '')}" for r in default]
    x = np.arange(len(default))
    width = 0.27 if before else 0.4
    left.bar(x - width, [r["seconds"] for r in default], width, label="default (certified)")
    left.bar(x, [r["seconds"] for r in sart], width, label="SART 30 (fixed, lit rows)")
    if before:
        left.bar(x + width, [r["seconds"] for r in before], width, label="main before the spec (SART 30)")
    left.set_xticks(x, labels, rotation=70, fontsize=6)
    left.set_yscale("log")
    left.set_ylabel("seconds per correct_panel")
    left.legend(fontsize=8)
    for group, marker in ((default, "o"), (sart, "s")):
        true = [max(r["true_rms_levels"], 1e-4) for r in group]
        proven = [max(r["rms_levels"], 1e-4) for r in group]
        right.scatter(true, proven, marker=marker, label=group[0]["solver"] if group else "")
    lim = [1e-4, max([1.0] + [r["rms_levels"] for r in default + sart])]
    right.plot(lim, lim, "k--", lw=0.8, label="proven = true")
    right.axhline(0.1, color="grey", lw=0.8, ls=":")
    right.set_xscale("log")
    right.set_yscale("log")
    right.set_xlabel("true RMS distance of the retina from the optimum's (/255)")
    right.set_ylabel("proven RMS distance (/255)")
    right.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
