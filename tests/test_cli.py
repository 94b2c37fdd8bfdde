"""The CLI end to end, as a user runs it: real subprocesses, real files."""

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from defectfix.defects import DefectMap
from defectfix.images import read_png16, save_png16
from defectfix.optics import DisplayGeometry

from conftest import run_cli, smooth_view


run = run_cli


def test_console_script_is_installed():
    script = shutil.which("defectfix")
    assert script, "the defectfix console script is not on PATH (pip install -e .)"
    proc = subprocess.run([script, "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "demo" in proc.stdout


def test_geometry_json_reports_published_comparison():
    data = json.loads(run("geometry", "--json").stdout)
    assert data["published_perceived_resolution"] == [146, 78]
    res = data["derived"]["perceived_resolution"]
    deviation = data["perceived_resolution_deviation_percent"]
    assert deviation[0] == pytest.approx(100 * (res[0] - 146) / 146)
    assert data["derived"]["field_of_view_deg"][0] == pytest.approx(29.4, abs=0.1)


def test_geometry_table_and_file(tmp_path):
    path = tmp_path / "g.toml"
    DisplayGeometry.prototype().replace(microlens_gap_mm=3.25).to_file(path)
    text = run("geometry", "--geometry", path).stdout
    # the published figures are the prototype's: no deviation row for another geometry
    assert "perceived_resolution" in text and "deviation" not in text


@pytest.mark.parametrize("suffix", ["json", "csv", "png"])
def test_simulate_then_classify(tmp_path, suffix):
    path = tmp_path / f"map.{suffix}"
    run("defects", "simulate", "--class", "III", "--width", 1280, "--height", 720, "--seed", 4, "--out", path)
    result = json.loads(run("defects", "classify", path, "--json").stdout)
    assert result["iso_class"] == "III"
    assert DefectMap.read(path) == DefectMap.simulate(1280, 720, iso_class="III", seed=4)


def test_correct_writes_outputs(tmp_path):
    geometry = DisplayGeometry.prototype().replace(display_width_px=160, display_height_px=90)
    geometry.to_file(tmp_path / "small.toml")
    save_png16(tmp_path / "view.png", smooth_view())
    DefectMap.simulate(160, 90, density_multiplier=100, seed=1).write(tmp_path / "map.json")
    out = tmp_path / "out"
    run("correct", "--image", tmp_path / "view.png", "--defects", tmp_path / "map.json",
        "--geometry", tmp_path / "small.toml", "--iterations", 10, "--out", out)
    corrected = np.load(out / "corrected.npy")
    assert corrected.shape == (90, 160, 3) and corrected.dtype == np.float32
    # 16-bit PNG holds the same panel to 1/65535.
    assert np.abs(read_png16(out / "corrected.png") - corrected).max() <= 1 / 65535 + 1e-7
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["solver"]["iterations"] == 10
    assert metrics["against_panel"]["corrected"]["psnr_db"] > metrics["against_panel"]["defective"]["psnr_db"]
    assert (out / "retina.png").stat().st_size > 1000
    # eye-box robust over a 2 x 2 pupil grid, and localized
    run("correct", "--image", tmp_path / "view.png", "--defects", tmp_path / "map.json",
        "--geometry", tmp_path / "small.toml", "--iterations", 5, "--pupils", "grid:2x2",
        "--localize-radius", 2, "--out", tmp_path / "robust")
    metrics = json.loads((tmp_path / "robust" / "metrics.json").read_text())
    assert metrics["projection"]["pupils"] == 4 and len(metrics["pupils"]) == 4


@pytest.mark.parametrize(
    "args, message",
    [
        (["defects", "classify", "missing.json"], "missing.json"),
        (["defects", "simulate", "--out", "x.json"], "exactly one of"),
        (["correct", "--image", "nope.png", "--defects", "m.json", "--out", "o"], "nope.png"),
        (["geometry", "--geometry", "bad.toml"], "bad.toml"),
    ],
)
def test_bad_input_gives_one_line_and_exit_code_2(tmp_path, args, message):
    (tmp_path / "bad.toml").write_text("[geometry]\nmicrolens_gap_mm = 5.0\n")
    proc = run(*args, cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("defectfix: error:") and message in lines[0]


def test_unknown_solver_is_rejected(tmp_path):
    save_png16(tmp_path / "view.png", smooth_view(90, 160))
    DefectMap(1280, 720, ()).write(tmp_path / "map.json")
    proc = run("correct", "--image", tmp_path / "view.png", "--defects", tmp_path / "map.json",
               "--solver", "magic", "--out", tmp_path / "o", check=False)
    assert proc.returncode == 2 and "available: " in proc.stderr and "sart" in proc.stderr


def test_demo_runs_with_no_arguments_and_writes_results(tmp_path):
    proc = run("demo", cwd=tmp_path)
    out = tmp_path / "defectfix-demo"
    for name in ("corrected.png", "corrected.npy", "metrics.json", "retina.png"):
        assert (out / name).exists(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["against_panel"]["corrected"]["psnr_db"] > metrics["against_panel"]["defective"]["psnr_db"] + 3
    assert "conventional magnifier" in proc.stdout and "corrected" in proc.stdout
    # hot and dead are whole pixels, only the stuck ones sub-pixels
    assert re.search(r"\d+ hot and \d+ dead pixels, \d+ stuck sub-pixels", " ".join(proc.stderr.split()))
    # the per-iteration time is the solve's own; the one-time set-up is reported beside it
    line = re.search(r"(\d+) iterations in ([\d.]+) s \(([\d.]+) ms each\), after ([\d.]+) s of one-time "
                     r"kernel setup", " ".join(proc.stdout.split()))
    assert line, proc.stdout
    count, seconds, each_ms = int(line[1]), float(line[2]), float(line[3])
    assert count == metrics["solver"]["iterations"] < metrics["solver"]["iteration_cap"]
    # the default stops on its certificate, and says so
    certificate = metrics["certificate"]
    assert certificate["certified"] and certificate["stopped_by"] == "certificate"
    assert certificate["within_db"] <= 0.1 or certificate["rms_levels"] <= 0.1
    assert re.search(rf"certified: within {certificate['within_db']:.3f} dB of the optimum's PSNR",
                     " ".join(proc.stdout.split()))
    # both printed rounded: seconds to 0.005 s, milliseconds to 0.05 ms
    assert each_ms == pytest.approx(1000 * seconds / count, abs=1000 * 0.005 / count + 0.05)
    assert seconds <= metrics["solver"]["seconds"] + 0.01


def test_batch_without_views_uses_the_bundled_test_images(tmp_path):
    from defectfix.images import TEST_IMAGES

    geometry = DisplayGeometry.prototype().replace(display_width_px=160, display_height_px=90)
    geometry.to_file(tmp_path / "small.toml")
    (tmp_path / "lot").mkdir()
    DefectMap.simulate(160, 90, density_multiplier=100, seed=2).write(tmp_path / "lot" / "p1.json")
    proc = run("batch", tmp_path / "lot", "--geometry", tmp_path / "small.toml", "--iterations", 2, "--serial",
               "--out", tmp_path / "out")
    said = " ".join(proc.stderr.split())
    assert "no --image or --test-images" in said and ", ".join(TEST_IMAGES) in said
    done = sorted(p.parent.name for p in (tmp_path / "out" / "panels" / "p1").glob("*/metrics.json"))
    assert done == sorted(TEST_IMAGES)
    rows = (tmp_path / "out" / "summary.csv").read_text().splitlines()
    assert len(rows) == 1 + len(TEST_IMAGES)


@pytest.mark.parametrize("args, message", [
    (["correct", "--image", "v.png", "--defects", "m.json", "--pupils", "grid:2x3", "--out", "o"], "square"),
    (["correct", "--image", "v.png", "--defects", "m.json", "--target", "retina", "--out", "o"], "target"),
    (["batch", "lot", "--pupils", "left", "--out", "o"], "grid:NxN"),
    (["bundle", "--defects", "m.json", "--pupils", "0,0", "--pupil-offset", "0.5", "0", "--out", "b"], "not both"),
    (["bundle", "--defects", "m.json", "--pupils", "grid:3x3", "--out", "b"], "one pupil position"),
])
def test_bad_pupils_solver_or_target_give_one_line(tmp_path, args, message):
    save_png16(tmp_path / "v.png", smooth_view(90, 160))
    DefectMap(1280, 720, ()).write(tmp_path / "m.json")
    (tmp_path / "lot").mkdir()
    proc = run(*args, cwd=tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("defectfix: error:") and message in lines[0], proc.stderr


def test_every_benchmark_module_has_a_bench_command():
    import pkgutil

    import typer.main

    import defectfix.bench
    from defectfix.cli import app

    modules = {info.name for info in pkgutil.iter_modules(defectfix.bench.__path__)}
    commands = typer.main.get_command(app).commands["bench"].commands
    assert set(commands) == modules


@pytest.mark.parametrize("package", ["defectfix.cli", "defectfix.defects"])
def test_package_modules_import_no_circle(package):
    """Within the package, the import graph (module- and function-level imports) is acyclic and no
    command module imports a private name of another module."""
    import ast
    import importlib
    import pkgutil
    from pathlib import Path

    root = importlib.import_module(package)
    names = [info.name for info in pkgutil.iter_modules(root.__path__)]
    graph = {}
    for name in names:
        tree = ast.parse(Path(root.__path__[0], f"{name}.py").read_text())
        edges = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                targets = [node.module] if node.module else [a.name for a in node.names]
                edges |= {t.split(".")[0] for t in targets if t.split(".")[0] in names}
                if node.module:
                    assert not [a.name for a in node.names if a.name.startswith("_")], (name, node.module)
        graph[name] = edges
    done, visiting = set(), []

    def visit(name):
        assert name not in visiting, f"import circle: {' -> '.join(visiting + [name])}"
        if name in done:
            return
        visiting.append(name)
        for other in graph[name]:
            visit(other)
        visiting.pop()
        done.add(name)

    for name in names:
        visit(name)


def test_bench_batch_takes_several_lot_sizes(tmp_path):
    import csv

    run("bench", "batch", "--small", "--panels", "1,2", "--rounds", 1, "--out", tmp_path)
    with open(tmp_path / "batch.csv") as f:
        rows = list(csv.DictReader(f))
    pooled = {(r["panels"], r["backend"]) for r in rows if r["backend"].startswith("process pool (2)")}
    assert pooled == {("1", "process pool (2)"), ("2", "process pool (2)")}


@pytest.mark.parametrize("panels", ["0", "16,x", ""])
def test_bench_batch_refuses_bad_lot_sizes_in_one_line(tmp_path, panels):
    proc = run("bench", "batch", "--panels", panels, "--out", tmp_path, check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--panels takes positive integers" in lines[0], proc.stderr
    assert not (tmp_path / "batch.csv").exists()
