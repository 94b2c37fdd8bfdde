"""The ``defectfix`` command line (Typer). Bad input: one line on stderr and exit code 2."""

from __future__ import annotations

import json
import sys
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Optional

import click
import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from .errors import DefectfixError

__all__ = ["app", "main"]

app = typer.Typer(help="Defect correction for near-eye light field displays.", no_args_is_help=True,
                  add_completion=False)
defects_app = typer.Typer(help="Simulate and classify ISO 13406-2 defect maps.", no_args_is_help=True)
app.add_typer(defects_app, name="defects")

console = Console(stderr=True)
out = Console()


class IsoClass(str, Enum):
    I = "I"
    II = "II"
    III = "III"
    IV = "IV"


class Target(str, Enum):
    panel = "panel"
    ideal = "ideal"


@contextmanager
def _progress():
    """A rich progress display on stderr (quiet when stderr is not a terminal)."""
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=True) as progress:
        yield progress


def _load_geometry(path: Optional[Path]):
    from .optics import DisplayGeometry

    return DisplayGeometry.from_file(path) if path else DisplayGeometry.prototype()


def _run_correction(view, defects, geometry, *, solver, iterations, target, pupils="center",
                    localize_radius_ei=None):
    """Build P (stacked over ``pupils``) with a progress bar, then solve with one."""
    from .eyebox import parse_pupils
    from .pipeline import correct_panel
    from .projection import build_eyebox_projection, build_projection

    offsets = parse_pupils(pupils, geometry)
    with _progress() as progress:
        task = progress.add_task(f"projection P (ray trace, {len(offsets)} pupil(s))", total=None)

        def on_rows(done, total):
            progress.update(task, completed=done, total=total)

        if len(offsets) == 1:
            projection = build_projection(geometry, pupil_offset_mm=tuple(offsets[0]), progress=on_rows)
        else:
            projection = build_eyebox_projection(geometry, pupils=offsets, progress=on_rows)
        progress.update(task, visible=False)
        solve_task = progress.add_task(f"{solver} iterations", total=iterations)

        def on_iteration(info):
            progress.advance(solve_task)
            return False

        return correct_panel(view, defects, geometry, projection=projection, solver=solver,
                             iterations=iterations, target=target, callback=on_iteration,
                             localize_radius_ei=localize_radius_ei)


def _print_metrics(result, title: str):
    from .report import summary_rows

    table = Table(title=title)
    table.add_column("retinal image")
    table.add_column("vs defect-free panel (PSNR / SSIM)", justify="right")
    table.add_column("vs ideal retina (PSNR / SSIM)", justify="right")
    for row in summary_rows(result.metrics):
        table.add_row(*row)
    out.print(table)
    if "pupils" in result.metrics:
        m = result.metrics
        out.print(f"{len(m['pupils'])} pupils: worst-pupil PSNR vs defect-free {m['worst_pupil_psnr_db_defective']:.2f} dB "
                  f"uncorrected, {m['worst_pupil_psnr_db_corrected']:.2f} dB corrected (table: centre pupil)")
    s, p = result.metrics["solver"], result.metrics["projection"]
    built = "cached" if p["from_cache"] else f"built in {p['build_seconds']:.2f} s"
    out.print(
        f"P: {p['rows']} x {p['columns']}, {p['nnz']} nonzeros ({built});"
        f" {s['method']}: {s['iterations']} iterations in {s['seconds']:.2f} s"
        f" ({1000 * s['seconds'] / max(1, s['iterations']):.1f} ms each, after {s['operator_setup_seconds']:.2f} s"
        f" of one-time kernel setup), KKT residual {s['kkt_residual']:.2e}"
    )


@app.command()
def demo(
    out_dir: Path = typer.Option(Path("defectfix-demo"), "--out", help="Output directory."),
    density_multiplier: float = typer.Option(10.0, help="Defect density as a multiple of ISO class IV."),
    image: str = typer.Option("astronaut", help="Bundled test image."),
    seed: int = typer.Option(0, help="Seed of the simulated defect map."),
    iterations: int = typer.Option(30, min=1, help="SART iterations."),
):
    """Correct the prototype panel showing a bundled image under a simulated defect map."""
    from .defects import DefectMap
    from .images import test_image
    from .optics import DisplayGeometry
    from .report import write_correction

    geometry = DisplayGeometry.prototype()
    view = test_image(image, aspect=geometry.display_width_mm / geometry.display_height_mm)
    defects = DefectMap.simulate(geometry.display_width_px, geometry.display_height_px,
                                 density_multiplier=density_multiplier, seed=seed)
    counts = defects.counts()
    console.print(f"prototype {geometry.display_width_px} x {geometry.display_height_px}, image '{image}', "
                  f"{density_multiplier:g}x class IV: {counts['type1']} hot, {counts['type2']} dead, "
                  f"{counts['type3']} stuck sub-pixels")
    result = _run_correction(view, defects, geometry, solver="sart", iterations=iterations, target="panel")
    title = f"defectfix demo: {density_multiplier:g}x ISO class IV defects, image '{image}'"
    paths = write_correction(result, out_dir, title=title)
    _print_metrics(result, title)
    out.print(f"wrote {', '.join(str(p) for p in paths.values())}")


@app.command()
def geometry(
    geometry_file: Optional[Path] = typer.Option(None, "--geometry", help="TOML geometry (default: prototype)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
):
    """Print the geometry's derived quantities beside the published prototype figures."""
    from .optics import PUBLISHED_PERCEIVED_RESOLUTION

    geom = _load_geometry(geometry_file)
    derived = geom.derived()
    res = derived["perceived_resolution"]
    published = PUBLISHED_PERCEIVED_RESOLUTION
    deviation = [100.0 * (r - p) / p for r, p in zip(res, published)]
    if as_json:
        out.print_json(json.dumps({"geometry": geom.to_dict(), "derived": derived,
                                   "published_perceived_resolution": list(published),
                                   "perceived_resolution_deviation_percent": deviation}))
        return
    table = Table(title=f"geometry: {geom.name}")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for key, value in derived.items():
        text = " x ".join(f"{v:.4g}" for v in value) if isinstance(value, list) else f"{value:.4g}"
        table.add_row(key, text)
    table.add_row("published perceived resolution", f"{published[0]} x {published[1]}")
    table.add_row("deviation from published", f"{deviation[0]:+.1f} % x {deviation[1]:+.1f} %")
    out.print(table)


@defects_app.command("simulate")
def defects_simulate(
    out_file: Path = typer.Option(..., "--out", help="Output map (.json, .csv or .png)."),
    iso_class: Optional[IsoClass] = typer.Option(None, "--class", help="Simulate the most a class allows."),
    density_multiplier: Optional[float] = typer.Option(None, help="Multiple of the class IV densities."),
    width: int = typer.Option(1280, min=1),
    height: int = typer.Option(720, min=1),
    seed: int = typer.Option(0),
    clusters: int = typer.Option(0, min=0, help="Extra clusters (pairs in a 5 x 5 window)."),
):
    """Simulate a seeded ISO 13406-2 defect map."""
    from .defects import DefectMap

    if (iso_class is None) == (density_multiplier is None):
        raise DefectfixError("give exactly one of --class and --density-multiplier")
    defects = DefectMap.simulate(width, height, iso_class=iso_class.value if iso_class else None,
                                 density_multiplier=density_multiplier, seed=seed, clusters=clusters)
    defects.write(out_file)
    out.print(f"wrote {out_file}: {defects.counts()}, class {defects.classify().iso_class}")


@defects_app.command("classify")
def defects_classify(
    map_file: Path = typer.Argument(..., help="Defect map (.json, .csv or .png)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
    width: Optional[int] = typer.Option(None, help="Panel width (for CSV maps without a size)."),
    height: Optional[int] = typer.Option(None, help="Panel height (for CSV maps without a size)."),
):
    """Classify a defect map into ISO 13406-2 class I-IV and say which counts decided it."""
    from .defects import DefectMap

    result = DefectMap.read(map_file, width=width, height=height).classify()
    if as_json:
        out.print_json(json.dumps(result.to_dict()))
        return
    out.print(f"class {result.iso_class}")
    for key, value in result.counts.items():
        out.print(f"  {key}: {value}")
    for reason in result.reasons:
        out.print(f"  {reason}")


@app.command()
def correct(
    image: Path = typer.Option(..., "--image", help="View image (PNG, JPEG, ...)."),
    defects_file: Path = typer.Option(..., "--defects", help="Defect map (.json, .csv or .png)."),
    geometry_file: Optional[Path] = typer.Option(None, "--geometry", help="TOML geometry (default: prototype)."),
    solver: str = typer.Option("sart", help="Solver name (see solvers.available())."),
    iterations: int = typer.Option(30, min=1),
    target: Target = typer.Option(Target.panel),
    pupils: str = typer.Option("center", help="Pupil positions solved for: 'center', 'grid:5x5' "
                               "(eye-box robust) or offsets 'x,y;x,y' in mm."),
    localize_radius: Optional[float] = typer.Option(None, help="Localized correction: only pixels within "
                                                    "this many elemental images of a defect change."),
    out_dir: Path = typer.Option(..., "--out", help="Output directory."),
):
    """Correct one panel: writes corrected.png (16-bit), corrected.npy and metrics.json."""
    import solvers

    from .defects import DefectMap
    from .images import load_image
    from .report import write_correction

    if solver not in solvers.available():
        raise DefectfixError(f"unknown solver {solver!r}; available: {', '.join(solvers.available())}")
    geom = _load_geometry(geometry_file)
    view = load_image(image)
    defects = DefectMap.read(defects_file, width=geom.display_width_px, height=geom.display_height_px)
    result = _run_correction(view, defects, geom, solver=solver, iterations=iterations, target=target.value,
                             pupils=pupils, localize_radius_ei=localize_radius)
    write_correction(result, out_dir, title=f"{image.name} with {defects_file.name}")
    _print_metrics(result, f"correct: {image.name}, {defects_file.name}")


def _register_command_modules() -> None:
    import importlib
    import pkgutil

    from . import commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        importlib.import_module(f"{commands.__name__}.{info.name}").register(app)


_register_command_modules()


def main() -> None:
    """Console entry point: runs the app and turns bad input into one line and exit code 2."""
    import solvers

    try:
        code = app(standalone_mode=False)
    except click.exceptions.Abort:
        console.print("aborted")
        sys.exit(130)
    except click.exceptions.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except (DefectfixError, solvers.ProblemError) as exc:
        print(f"defectfix: error: {exc}", file=sys.stderr)
        sys.exit(2)
    sys.exit(code or 0)
