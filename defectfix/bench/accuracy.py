"""``defectfix bench accuracy``: which solver gets closest to the best possible correction, how fast.

For every ISO 13406-2 density (classes II, III, IV, 10x and 100x class IV), bundled test image
and seed, the prototype's panel is corrected by every registered solver and by the reference
optimum (:class:`solvers.Reference`, with its certificate). Every solver starts from the
defective panel, as :func:`defectfix.pipeline.correct_panel` does, and runs until its PSNR is
within ``stop_within_db`` of the reference's, ``max_iter`` or ``time_limit_s``. Recorded: PSNR and
SSIM of the corrected retinal image against both targets (the defect-free panel's retinal image
and the ideal one), the objective, against iteration and solver time (the benchmark's own
callback work excluded), the gap to the reference, and the uncorrected and conventional-
magnifier baselines. Writes ``accuracy.csv``, ``accuracy_trace.csv``, ``accuracy.md``,
``accuracy.png`` (PSNR vs time, one panel per density) and ``accuracy_gap.png``.
"""

from __future__ import annotations

import csv
import logging
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["AccuracyConfig", "DENSITIES", "replot", "run_accuracy"]

log = logging.getLogger(__name__)

#: Density label -> keyword arguments of :meth:`DefectMap.simulate`.
DENSITIES = {
    "II": {"iso_class": "II"},
    "III": {"iso_class": "III"},
    "IV": {"iso_class": "IV"},
    "10x IV": {"density_multiplier": 10.0},
    "100x IV": {"density_multiplier": 100.0},
}

_WITHIN_DB = 0.1  # the accuracy the table reports iterations and seconds for
_SSIM_AT = (1, 3, 10, 30, 100, 300, 1000, 3000)


@dataclass
class AccuracyConfig:
    """What one benchmark run covers.

    Attributes
    ----------
    panel : (int, int) or None
        (width, height) of a smaller panel with the prototype's optics; None: the prototype.
    images, densities, seeds
        Bundled test images, keys of :data:`DENSITIES`, defect-map seeds.
    solvers : tuple of str or None
        Registry names; None: every registered solver but 'reference'.
    max_iter, time_limit_s : int, float
        Per solver run.
    stop_within_db : float
        A run stops once its PSNR (panel target) is within this of the reference's, or above
        ``psnr_ceiling_db``.
    psnr_ceiling_db : float
        PSNR above which differences are not counted (default 60 dB: rounding to 8 bits alone
        gives 58.9 dB, so no 8-bit panel can show a difference up there). Runs stop there, and
        "within 0.1 dB" compares ``min(PSNR, ceiling)`` with ``min(reference, ceiling)``; the
        CSV keeps the raw values.
    reference_kkt_tol, reference_max_iter : float, int
        The reference's certificate target and iteration cap.
    target : {'panel', 'ideal'}
        What the solvers fit (both are measured).
    """

    panel: tuple | None = None
    images: tuple = ("astronaut", "coffee", "chelsea")
    densities: tuple = tuple(DENSITIES)
    seeds: tuple = (0, 1)
    solvers: tuple | None = None
    max_iter: int = 3000
    time_limit_s: float = 30.0
    stop_within_db: float = 0.05
    psnr_ceiling_db: float = 60.0
    reference_kkt_tol: float = 1e-5
    reference_max_iter: int = 1500
    target: str = "panel"

    @classmethod
    def quick(cls) -> "AccuracyConfig":
        """About a minute: a 320 x 180 panel, one image, one seed, three densities."""
        return cls(panel=(320, 180), images=("astronaut",), densities=("IV", "10x IV", "100x IV"),
                   seeds=(0,), max_iter=300, time_limit_s=3.0, reference_max_iter=3000)


@dataclass
class _Trace:
    """Per-iteration record of one solver run (benchmark callback)."""

    iteration: list = field(default_factory=list)
    seconds: list = field(default_factory=list)
    objective: list = field(default_factory=list)
    psnr_panel: list = field(default_factory=list)
    psnr_ideal: list = field(default_factory=list)
    ssim: dict = field(default_factory=dict)  # iteration -> (ssim_panel, ssim_ideal)


class _Scene:
    """One (image, defect map): the problem, its targets and the metric helpers."""

    def __init__(self, projection, panel, ideal, defects, target: str):
        import solvers

        from ..metrics import compare
        from ..pipeline import lit_region, solver_operator

        self.projection = projection
        self.box = lit_region(projection)
        H, W = panel.shape[:2]
        self.shape = projection.retina_shape
        mask = defects.fixed_mask.reshape(H * W, 3)
        values = defects.fixed_values.reshape(H * W, 3)
        self.x0 = np.where(mask, values, panel.reshape(H * W, 3)).astype(np.float32)
        # The target in float64: a float32-rounded P m0 leaves ~1e-8 residuals on every retinal
        # sample, which the float64 solvers then chase (and which stall jaxopt's L-BFGS-B).
        matrix = projection.matrix
        defect_free = np.asarray(matrix @ panel.reshape(H * W, 3).astype(np.float64))
        self.references = {"panel": defect_free.reshape(*self.shape, 3),
                           "ideal": np.asarray(ideal, dtype=np.float64)}
        goal = self.references[target].reshape(-1, 3)
        self.goal = goal
        self.problem = solvers.Problem(solver_operator(projection), goal, mask, values)
        self.crops = {k: v[self.box] for k, v in self.references.items()}
        self.compare = compare
        residual = self.problem.residual(self.x0)
        self.start = (self.problem.objective(self.x0), *self.psnr(self.retina(residual)))

    def retina(self, residual) -> np.ndarray:
        """The retinal image ``P x`` from the solver's residual ``P x - r``, shape (M_y, M_x, 3)."""
        return (self.goal + np.asarray(residual, dtype=np.float64)).reshape(*self.shape, 3)

    def psnr(self, retina) -> tuple[float, float]:
        crop = retina[self.box]
        out = []
        for key in ("panel", "ideal"):
            mse = float(np.mean(np.square(crop - self.crops[key])))
            out.append(math.inf if mse == 0 else -10.0 * math.log10(mse))
        return out[0], out[1]

    def metrics(self, x) -> dict:
        """PSNR and SSIM of ``P x`` (float64) against both targets, over the lit field."""
        retina = np.asarray(self.projection.matrix @ np.asarray(x, np.float64))
        crop = retina.reshape(*self.shape, 3)[self.box]
        panel = self.compare(self.crops["panel"], crop)
        ideal = self.compare(self.crops["ideal"], crop)
        return {"psnr_panel_db": panel.psnr_db, "ssim_panel": panel.ssim,
                "psnr_ideal_db": ideal.psnr_db, "ssim_ideal": ideal.ssim}

    def ssim(self, retina) -> tuple[float, float]:
        from ..metrics import ssim

        crop = retina[self.box]
        return ssim(self.crops["panel"], crop), ssim(self.crops["ideal"], crop)


def _timed_run(scene: _Scene, method: str, options: dict, *, max_iter: int, time_limit_s: float,
               stop_psnr: float | None):
    """Run one solver with the benchmark's callback; returns (result, trace).

    Solver time of iteration k is the solver's ``elapsed_s`` minus the time spent from each
    earlier iteration's time stamp to the return of the callback (building the callback's
    arguments and the benchmark's own metrics), both on the solver's clock (what happens before
    its run starts is neither: counting it as overhead made later times negative under load).
    """
    import solvers

    trace = _Trace()
    start_objective, start_panel, start_ideal = scene.start  # iteration 0: the defective panel
    trace.iteration.append(0)
    trace.seconds.append(0.0)
    trace.objective.append(start_objective)
    trace.psnr_panel.append(start_panel)
    trace.psnr_ideal.append(start_ideal)
    overhead = [0.0]  # callback time up to the previous iteration
    origin = [None]  # the solver's own clock origin (its elapsed_s counts from there)

    def callback(info):
        if origin[0] is None:  # measure from the solver's origin, not from before the call
            origin[0] = time.perf_counter() - info["elapsed_s"]
        seconds = info["elapsed_s"] - overhead[0]
        retina = scene.retina(info["residual"])
        p_panel, p_ideal = scene.psnr(retina)
        k = info["iteration"]
        trace.iteration.append(k)
        trace.seconds.append(seconds)
        trace.objective.append(info["objective"])
        trace.psnr_panel.append(p_panel)
        trace.psnr_ideal.append(p_ideal)
        if k in _SSIM_AT:
            trace.ssim[k] = scene.ssim(retina)
        stop = seconds >= time_limit_s or (stop_psnr is not None and p_panel >= stop_psnr)
        overhead[0] = time.perf_counter() - origin[0] - seconds
        return stop

    result = solvers.solve(scene.problem, method=method, x0=scene.x0, max_iter=max_iter, tol=0.0,
                           callback=callback, **options)
    return result, trace


def _first_within(trace: _Trace, psnr_ref: float, within_db: float, ceiling: float):
    """(iteration, seconds) of the first iterate within ``within_db`` of ``min(psnr_ref,
    ceiling)``, else (None, None)."""
    for k, seconds, value in zip(trace.iteration, trace.seconds, trace.psnr_panel):
        if min(value, ceiling) >= min(psnr_ref, ceiling) - within_db:
            return k, seconds
    return None, None


def _certified_db(psnr_ref: float, gap: float, entries: int) -> float:
    """How far the true optimum's PSNR can be from the reference's, from its duality gap.

    ``||P x - P x*||^2 <= 2 gap`` bounds the change of the root-mean-square error over the
    ``entries`` lit retinal values by ``delta = sqrt(2 gap / entries)``.
    """
    if not math.isfinite(psnr_ref):
        return math.nan
    rms = 10.0 ** (-psnr_ref / 20.0)
    delta = math.sqrt(max(gap, 0.0) * 2.0 / entries)
    if delta >= rms:
        return math.inf
    return 20.0 * max(math.log10((rms + delta) / rms), math.log10(rms / (rms - delta)))


def _log_spaced(iterations: list) -> set:
    """Iterations kept in the trace CSV: about 12 per decade, plus the last."""
    keep = {0} | {int(round(10 ** (e / 12))) for e in range(0, 12 * 6)}
    keep |= set(_SSIM_AT)
    if iterations:
        keep.add(iterations[-1])
    return keep


def run_accuracy(out_dir, config: AccuracyConfig | None = None, *, progress=None) -> dict:
    """Run the benchmark and write CSV, Markdown and PNG under ``out_dir``.

    Parameters
    ----------
    out_dir : path
    config : AccuracyConfig, optional
        Default: the full benchmark.
    progress : callable(str), optional
        Called with a line after every problem.

    Returns
    -------
    dict
        ``rows`` (one per problem and solver, baselines and reference included), ``summary``
        (the Markdown text), ``paths`` and ``seconds``.
    """
    import solvers

    from ..defects import DefectMap
    from ..images import test_image
    from ..pipeline import magnifier_view
    from ..projection import ideal_retina
    from ..pupils import projection_for
    from ..resample import resample_view

    config = config or AccuracyConfig()
    begin = time.perf_counter()
    geometry = _geometry(config)
    names = list(config.solvers or [n for n in solvers.available() if n != "reference"])
    projection = projection_for(geometry)
    aspect = geometry.display_width_mm / geometry.display_height_mm
    W, H = geometry.display_width_px, geometry.display_height_px

    rows: list[dict] = []
    traces: list[tuple[dict, _Trace]] = []
    warmup: dict[str, float] = {}
    for image in config.images:
        view = test_image(image, aspect=aspect)
        panel = resample_view(view, geometry)
        ideal = ideal_retina(view, geometry, projection.sampling)
        for density in config.densities:
            for seed in config.seeds:
                defects = DefectMap.simulate(W, H, seed=seed, **DENSITIES[density])
                scene = _Scene(projection, panel, ideal, defects, config.target)
                base = {"image": image, "density": density, "seed": seed,
                        "defective_subpixels": int(defects.fixed_mask.sum())}
                rows.extend(_baselines(scene, view, defects, magnifier_view, base))
                if not base["defective_subpixels"]:
                    log.warning("%s on this panel simulates no defect: nothing to correct", density)
                    continue
                ref_row, ref_trace = _reference(scene, config, base)
                rows.append(ref_row)
                traces.append((ref_row, ref_trace))
                if not warmup:
                    warmup = _warm_up(scene, names)
                for name in names:
                    ceiling = config.psnr_ceiling_db
                    result, trace = _timed_run(
                        scene, name, {}, max_iter=config.max_iter,
                        time_limit_s=config.time_limit_s,
                        stop_psnr=min(ref_row["psnr_panel_db"] - config.stop_within_db, ceiling))
                    row = _solver_row(scene, name, result, trace, ref_row, base, ceiling)
                    rows.append(row)
                    traces.append((row, trace))
                if progress:
                    progress(f"{image} {density} seed {seed}: reference "
                             f"{ref_row['psnr_panel_db']:.2f} dB; " + ", ".join(
                                 f"{r['solver']} {r['psnr_panel_db']:.2f} dB"
                                 for r in rows[-len(names):]))
    seconds = time.perf_counter() - begin
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out_dir / "accuracy.csv", "trace": out_dir / "accuracy_trace.csv",
             "md": out_dir / "accuracy.md", "png": out_dir / "accuracy.png",
             "gap_png": out_dir / "accuracy_gap.png"}
    _write_csv(paths["csv"], rows)
    _write_trace(paths["trace"], traces)
    summary = _markdown(rows, config, names, geometry, projection, warmup, seconds)
    paths["md"].write_text(summary)
    _plot_psnr(paths["png"], traces, config, names)
    _plot_gap(paths["gap_png"], traces, config, names)
    return {"rows": rows, "summary": summary, "paths": paths, "seconds": seconds}


def _baselines(scene: _Scene, view, defects, magnifier_view, base: dict) -> list[dict]:
    uncorrected = dict(base, solver="uncorrected", **scene.metrics(scene.x0),
                       objective=scene.problem.objective(scene.x0))
    clean, broken = magnifier_view(view, defects)
    m = scene.compare(clean, broken)
    magnifier = dict(base, solver="magnifier", psnr_panel_db=m.psnr_db, ssim_panel=m.ssim)
    return [uncorrected, magnifier]


def _reference(scene: _Scene, config: AccuracyConfig, base: dict):
    options = {"kkt_tol": config.reference_kkt_tol}
    result, trace = _timed_run(scene, "reference", options, max_iter=config.reference_max_iter,
                               time_limit_s=math.inf, stop_psnr=None)
    metrics = scene.metrics(result.x)
    entries = int(np.prod(scene.crops["panel"].shape))
    gap = float(result.info["duality_gap"])
    half = trace.psnr_panel[(len(trace.psnr_panel) - 1) // 2] if trace.psnr_panel else math.nan
    return dict(
        base, solver="reference", **metrics, objective=result.objective,
        kkt_residual=result.kkt_residual, duality_gap=gap,
        psnr_certified_db=_certified_db(metrics["psnr_panel_db"], gap, entries),
        psnr_drift_db=metrics["psnr_panel_db"] - half,
        gap_bound_share=gap / (scene.start[0] - result.objective)
        if scene.start[0] > result.objective else 0.0,
        strategy=result.info["strategy"], iterations=result.iterations,
        seconds=trace.seconds[-1] if trace.seconds else 0.0, stop_reason=result.stop_reason,
    ), trace


def _warm_up(scene: _Scene, names) -> dict:
    """One short run per solver, so that one-time costs (jaxopt's compilation, the cached
    Lipschitz estimate and column compaction) are not charged to the first problem."""
    import solvers

    times = {}
    for name in names:
        t = time.perf_counter()
        solvers.solve(scene.problem, method=name, x0=scene.x0, max_iter=2, tol=0.0)
        times[name] = time.perf_counter() - t
    return times


def _solver_row(scene: _Scene, name, result, trace: _Trace, ref: dict, base: dict,
                ceiling: float) -> dict:
    metrics = scene.metrics(result.x)
    k, s = _first_within(trace, ref["psnr_panel_db"], _WITHIN_DB, ceiling)
    f_ref, f_start = ref["objective"], scene.start[0]
    share = (result.objective - f_ref) / (f_start - f_ref) if f_start > f_ref else 0.0
    return dict(
        base, solver=name, **metrics, objective=result.objective, objective_gap_share=share,
        psnr_gap_db=ref["psnr_panel_db"] - metrics["psnr_panel_db"],
        psnr_gap_capped_db=min(ref["psnr_panel_db"], ceiling) - min(metrics["psnr_panel_db"],
                                                                    ceiling),
        kkt_residual=result.kkt_residual, iterations=result.iterations,
        seconds=trace.seconds[-1] if trace.seconds else 0.0, stop_reason=result.stop_reason,
        iterations_to_0p1db=k, seconds_to_0p1db=s,
    )


# ------------------------------------------------------------------------------ output

_COLUMNS = ["image", "density", "seed", "defective_subpixels", "solver", "psnr_panel_db",
            "ssim_panel", "psnr_ideal_db", "ssim_ideal", "objective", "objective_gap_share",
            "psnr_gap_db", "psnr_gap_capped_db", "kkt_residual", "iterations", "seconds", "stop_reason",
            "iterations_to_0p1db", "seconds_to_0p1db", "duality_gap", "psnr_certified_db",
            "psnr_drift_db", "gap_bound_share", "strategy"]


def _fmt(value):
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return value


def _write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row.get(k)) for k in _COLUMNS})


def _write_trace(path: Path, traces) -> None:
    fields = ["image", "density", "seed", "solver", "iteration", "seconds", "objective",
              "psnr_panel_db", "psnr_ideal_db", "ssim_panel", "ssim_ideal"]
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        for row, trace in traces:
            keep = _log_spaced(trace.iteration)
            for i, k in enumerate(trace.iteration):
                if k not in keep:
                    continue
                ssim_panel, ssim_ideal = trace.ssim.get(k, (None, None))
                writer.writerow({
                    "image": row["image"], "density": row["density"], "seed": row["seed"],
                    "solver": row["solver"], "iteration": k, "seconds": _fmt(trace.seconds[i]),
                    "objective": _fmt(trace.objective[i]),
                    "psnr_panel_db": _fmt(trace.psnr_panel[i]),
                    "psnr_ideal_db": _fmt(trace.psnr_ideal[i]),
                    "ssim_panel": _fmt(ssim_panel), "ssim_ideal": _fmt(ssim_ideal),
                })


def _geometry(config: AccuracyConfig):
    """The prototype, or its optics on the config's smaller panel (the markdown adds the size)."""
    from ..optics import DisplayGeometry

    geometry = DisplayGeometry.prototype()
    if config.panel is None:
        return geometry
    width, height = config.panel
    return geometry.replace(display_width_px=int(width), display_height_px=int(height), name="prototype optics")


def _median(values):
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return float(np.median(values)) if values else None


def _cell(value, spec="{:.3g}", none="-"):
    return none if value is None else spec.format(value)


def _gap_cell(rows, ceiling: float) -> str:
    """The table's gap to the reference: median / max of the capped gaps, and where the cap hid
    a gap (both PSNRs above it), the uncapped median beside it, so +0.000 does not read as equal."""
    gaps = [r["psnr_gap_capped_db"] for r in rows]
    cell = f"{_cell(_median(gaps), '{:+.3f}')} / {_cell(max(gaps), '{:+.3f}')}"
    raw = [r["psnr_gap_db"] for r in rows]
    if any(abs(a - b) > 5e-4 for a, b in zip(raw, gaps) if not math.isnan(a)):
        cell += f" (uncapped {_cell(_median(raw), '{:+.1f}')}: above {ceiling:g} dB no 8-bit panel differs)"
    return cell


def _markdown(rows, config, names, geometry, projection, warmup, seconds) -> str:
    import solvers

    ceiling = config.psnr_ceiling_db
    lines = [
        "# Solver accuracy benchmark",
        "",
        f"`defectfix bench accuracy{' --quick' if config.panel else ''}`: {geometry.name} "
        f"({geometry.display_width_px} x {geometry.display_height_px} panel), P "
        f"{projection.matrix.shape[0]} x {projection.matrix.shape[1]} with "
        f"{projection.matrix.nnz} entries; images {', '.join(config.images)}; seeds "
        f"{', '.join(map(str, config.seeds))}; target '{config.target}'. Every run starts from "
        f"the defective panel and stops within {config.stop_within_db} dB of the reference "
        f"PSNR, above {ceiling:g} dB, at {config.max_iter} iterations or at "
        f"{config.time_limit_s:g} s of solver time. PSNR / SSIM over the fully lit field; "
        f"medians over images and seeds. Gaps and 'within 0.1 dB' compare PSNRs capped at "
        f"{ceiling:g} dB (rounding to 8 bits alone gives 58.9 dB: no 8-bit panel shows a "
        f"difference above that); the CSV has the raw values. Times on "
        f"{platform.machine()} ({platform.processor() or 'cpu'}), shared with other work: "
        f"compare them within this table. Total {seconds / 60:.1f} min.",
        "",
        "Reference: `solvers.Reference` (float64 accelerated projected gradient, stopped at a "
        f"KKT residual of {config.reference_kkt_tol:g} or {config.reference_max_iter} "
        "iterations; `lsq_linear` when the problem is small). 'certified' is the largest PSNR "
        "error its duality gap allows (a loose bound); 'drift' is how much its PSNR still moved "
        "over the second half of its run. 'objective gap left' is (f - f_ref) / (f_start - "
        "f_ref), the share of the possible decrease from the defective panel not yet made "
        "(negative: below the reference; SART minimises a weighted objective). Iteration 0 is "
        "the defective start.",
        "",
        f"| density | solver | PSNR vs panel (dB) | gap to ref (dB, PSNRs capped at {ceiling:g}), median / max "
        f"| SSIM vs panel | PSNR vs ideal (dB) | SSIM vs ideal | within 0.1 dB (capped at {ceiling:g}) "
        "| iterations to 0.1 dB "
        "| seconds to 0.1 dB | objective gap left | KKT residual | iterations, seconds |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for density in config.densities:
        here = [r for r in rows if r["density"] == density]

        def of(solver):
            return [r for r in here if r["solver"] == solver]

        ref = of("reference")
        certified = _median([r["psnr_certified_db"] for r in ref])
        ref_psnr = _median([r["psnr_panel_db"] for r in ref])
        drift = _median([abs(r["psnr_drift_db"]) for r in ref])
        certified = ("n/a (above the ceiling)" if ref_psnr is not None and ref_psnr > ceiling
                     else f"certified ±{_cell(certified, '{:.2g}')}, drift {_cell(drift, '{:.1g}')}")
        lines.append(
            f"| {density} | reference | {_cell(ref_psnr, '{:.3f}')} "
            f"| {certified} "
            f"| {_cell(_median([r['ssim_panel'] for r in ref]), '{:.5f}')} "
            f"| {_cell(_median([r['psnr_ideal_db'] for r in ref]), '{:.3f}')} "
            f"| {_cell(_median([r['ssim_ideal'] for r in ref]), '{:.5f}')} | - | - | - "
            f"| bound {_cell(_median([r['gap_bound_share'] for r in ref]))} "
            f"| {_cell(_median([r['kkt_residual'] for r in ref]))} "
            f"| {_cell(_median([r['iterations'] for r in ref]), '{:.0f}')}, "
            f"{_cell(_median([r['seconds'] for r in ref]), '{:.1f}')} s |")
        for name in names:
            mine = of(name)
            if not mine:
                continue
            within = [r for r in mine if r["iterations_to_0p1db"] is not None]
            lines.append(
                f"| {density} | {name} | {_cell(_median([r['psnr_panel_db'] for r in mine]), '{:.3f}')} "
                f"| {_gap_cell(mine, ceiling)} "
                f"| {_cell(_median([r['ssim_panel'] for r in mine]), '{:.5f}')} "
                f"| {_cell(_median([r['psnr_ideal_db'] for r in mine]), '{:.3f}')} "
                f"| {_cell(_median([r['ssim_ideal'] for r in mine]), '{:.5f}')} "
                f"| {len(within)}/{len(mine)} "
                f"| {_cell(_median([r['iterations_to_0p1db'] for r in within]), '{:.0f}')} "
                f"| {_cell(_median([r['seconds_to_0p1db'] for r in within]), '{:.2f}')} "
                f"| {_cell(_median([r['objective_gap_share'] for r in mine]))} "
                f"| {_cell(_median([r['kkt_residual'] for r in mine]))} "
                f"| {_cell(_median([r['iterations'] for r in mine]), '{:.0f}')}, "
                f"{_cell(_median([r['seconds'] for r in mine]), '{:.1f}')} s |")
        for name in ("uncorrected", "magnifier"):
            base = of(name)
            ideal = (f"{_cell(_median([r.get('psnr_ideal_db') for r in base]), '{:.3f}')} "
                     f"| {_cell(_median([r.get('ssim_ideal') for r in base]), '{:.5f}')}")
            lines.append(
                f"| {density} | {name} | {_cell(_median([r['psnr_panel_db'] for r in base]), '{:.3f}')} "
                f"| - | {_cell(_median([r['ssim_panel'] for r in base]), '{:.5f}')} | {ideal} "
                "| - | - | - | - | - | - |")
    lines += [
        "",
        "The magnifier rows compare a conventional magnifier HMD's defective view with its clean "
        "one (no correction possible); 'vs panel' there means vs the clean magnified view.",
        "",
        "One-time set-up before the timed runs (warm-up, 2 iterations each): "
        + ", ".join(f"{k} {v:.1f} s" for k, v in warmup.items()) + ".",
        "",
        f"Solvers: {', '.join(names)} (solvers {getattr(solvers, '__version__', '')}".rstrip()
        + f"; jaxopt backends {'on' if solvers.JAXOPT_AVAILABLE else 'not installed'}).",
        "",
    ]
    return "\n".join(lines)


def _plot_psnr(path: Path, traces, config: AccuracyConfig, names) -> None:
    """PSNR vs solver time per solver, one panel per density (first image and seed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    densities = list(config.densities)
    ceiling = config.psnr_ceiling_db
    fig, axes = plt.subplots(1, len(densities), figsize=(4.2 * len(densities), 3.8),
                             constrained_layout=True, squeeze=False)
    image, seed = config.images[0], config.seeds[0]
    colours = {name: f"C{i}" for i, name in enumerate(names)}
    for ax, density in zip(axes[0], densities):
        here = [(r, t) for r, t in traces
                if (r["image"], r["density"], r["seed"]) == (image, density, seed)]
        refs = [r["psnr_panel_db"] for r, _ in here if r["solver"] == "reference"]
        top = min(refs[0], ceiling) if refs else ceiling
        for row, trace in here:
            if row["solver"] == "reference":
                label = "reference" if row["psnr_panel_db"] <= ceiling else \
                    f"{ceiling:g} dB (reference {row['psnr_panel_db']:.0f} dB)"
                ax.axhline(top, color="k", ls="--", lw=1, label=label)
                ax.axhline(top - _WITHIN_DB, color="k", ls=":", lw=1, label="- 0.1 dB")
                continue
            t = np.maximum(np.asarray(trace.seconds), 1e-3)
            ax.plot(t, np.minimum(trace.psnr_panel, top + 0.25), color=colours[row["solver"]],
                    lw=1.3, label=row["solver"])
        starts = [t.psnr_panel[0] for r, t in here if t.psnr_panel and
                  math.isfinite(t.psnr_panel[0]) and t.psnr_panel[0] < top]
        top = top if math.isfinite(top) else ceiling
        ax.set_ylim(max(min(starts, default=top - 1), top - 10) - 0.5, top + 0.5)
        ax.set_xscale("log")
        ax.set_title(f"{density} ({image}, seed {seed})")
        ax.set_xlabel("solver time (s); 1 ms = start")
        ax.set_ylabel("PSNR vs defect-free panel (dB)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _plot_gap(path: Path, traces, config: AccuracyConfig, names) -> None:
    """Reference PSNR minus solver PSNR (both capped) vs solver time, every image and seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    densities = list(config.densities)
    ceiling = config.psnr_ceiling_db
    fig, axes = plt.subplots(1, len(densities), figsize=(4.2 * len(densities), 3.8),
                             constrained_layout=True, squeeze=False, sharey=True)
    colours = {name: f"C{i}" for i, name in enumerate(names)}
    refs = {(r["image"], r["density"], r["seed"]): r["psnr_panel_db"] for r, _ in traces
            if r["solver"] == "reference"}
    for ax, density in zip(axes[0], densities):
        seen = set()
        for row, trace in traces:
            if row["density"] != density or row["solver"] == "reference" or not trace.seconds:
                continue
            ref = min(refs[(row["image"], row["density"], row["seed"])], ceiling)
            gap = np.maximum(ref - np.minimum(np.asarray(trace.psnr_panel), ceiling), 1e-3)
            label = None if row["solver"] in seen else row["solver"]
            seen.add(row["solver"])
            ax.plot(np.maximum(np.asarray(trace.seconds), 1e-3), gap,
                    color=colours[row["solver"]], lw=1, alpha=0.7, label=label)
        ax.axhline(_WITHIN_DB, color="k", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{density} (all images and seeds)")
        ax.set_xlabel("solver time (s); 1 ms = start")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"min(reference, {ceiling:g} dB) - PSNR (dB)")
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def replot(out_dir) -> dict:
    """Draw ``accuracy.png`` and ``accuracy_gap.png`` again from the CSVs in ``out_dir``.

    The traces come from ``accuracy_trace.csv``, which keeps about 12 iterations per decade.
    """
    out_dir = Path(out_dir)

    def number(text):
        return float(text) if text not in ("", None) else math.nan

    rows = list(csv.DictReader(open(out_dir / "accuracy.csv", newline="")))
    traces: dict[tuple, _Trace] = {}
    for t in csv.DictReader(open(out_dir / "accuracy_trace.csv", newline="")):
        trace = traces.setdefault((t["image"], t["density"], t["seed"], t["solver"]), _Trace())
        trace.iteration.append(int(t["iteration"]))
        trace.seconds.append(number(t["seconds"]))
        trace.objective.append(number(t["objective"]))
        trace.psnr_panel.append(number(t["psnr_panel_db"]))
        trace.psnr_ideal.append(number(t["psnr_ideal_db"]))
    starts = {(r["image"], r["density"], r["seed"]): r for r in rows if r["solver"] == "uncorrected"}
    pairs = []
    for row in rows:
        key = (row["image"], row["density"], row["seed"], row["solver"])
        trace = traces.get(key)
        if trace is None:
            continue
        start = starts.get(key[:3])
        if trace.iteration[:1] != [0] and start is not None:  # older files: start from its row
            trace.iteration.insert(0, 0)
            trace.seconds.insert(0, 0.0)
            trace.objective.insert(0, number(start["objective"]))
            trace.psnr_panel.insert(0, number(start["psnr_panel_db"]))
            trace.psnr_ideal.insert(0, number(start["psnr_ideal_db"]))
        pairs.append((dict(row, psnr_panel_db=number(row["psnr_panel_db"])), trace))

    def ordered(column):
        return tuple(dict.fromkeys(r[column] for r in rows))

    names = [n for n in ordered("solver") if n not in ("reference", "uncorrected", "magnifier")]
    config = AccuracyConfig(images=ordered("image"), densities=ordered("density"),
                            seeds=ordered("seed"))
    paths = {"png": out_dir / "accuracy.png", "gap_png": out_dir / "accuracy_gap.png"}
    _plot_psnr(paths["png"], pairs, config, names)
    _plot_gap(paths["gap_png"], pairs, config, names)
    return paths
