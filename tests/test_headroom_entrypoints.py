"""``--headroom`` at every entry point (CLI correct / demo, batch, the service, bundles): H = 0 is
the output without the option bit for bit, H > 0 dims the content, a bad H is one clear error.

The oracle of H > 0 is ``correct_panel`` on content the test dims itself (a hand-made
``(1 - H) m0``), not the headroom code."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from defectfix.defects import DefectMap
from defectfix.images import save_png16
from defectfix.optics import DisplayGeometry

from conftest import smooth_view


def run(*args, cwd=None, check=True):
    proc = subprocess.run([sys.executable, "-m", "defectfix", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=300, env={**os.environ, "COLUMNS": "200"})
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}")
    return proc


def _one_error_line(proc, *fragments):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("defectfix: error:"), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.fixture(scope="module")
def panel_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("headroom_cli")
    geometry = DisplayGeometry.prototype().replace(display_width_px=160, display_height_px=90)
    geometry.to_file(folder / "small.toml")
    save_png16(folder / "view.png", smooth_view())
    DefectMap.simulate(160, 90, density_multiplier=100, seed=1).write(folder / "map.json")
    return folder


def _correct(folder, out, *extra):
    run("correct", "--image", folder / "view.png", "--defects", folder / "map.json", "--geometry",
        folder / "small.toml", "--iterations", 4, "--no-figures", "--out", folder / out, *extra)
    return np.load(folder / out / "corrected.npy"), json.loads((folder / out / "metrics.json").read_text())


def test_cli_correct_headroom_zero_is_the_output_without_the_option(panel_files):
    plain, plain_metrics = _correct(panel_files, "plain")
    zero, zero_metrics = _correct(panel_files, "zero", "--headroom", 0)
    np.testing.assert_array_equal(zero, plain)
    assert zero_metrics["against_panel"] == plain_metrics["against_panel"]
    assert zero_metrics["headroom"] == {"fraction": 0.0, "peak": 1.0}


def test_cli_correct_headroom_dims_the_content(panel_files):
    from defectfix.images import load_image
    from defectfix.pipeline import correct_panel
    from defectfix.resample import resample_view

    dimmed, metrics = _correct(panel_files, "dimmed", "--headroom", 0.1)
    assert metrics["headroom"] == {"fraction": 0.1, "peak": pytest.approx(0.9)}
    # oracle: correct_panel on the view and its resampled panel dimmed by hand
    geometry = DisplayGeometry.from_file(panel_files / "small.toml")
    view = load_image(panel_files / "view.png")
    defects = DefectMap.read(panel_files / "map.json", width=160, height=90)
    panel = resample_view(view, geometry)
    expected = correct_panel(view * np.float32(0.9), defects, geometry, panel=panel * np.float32(0.9),
                             solver="sart", iterations=4, target="panel").corrected_panel
    np.testing.assert_allclose(dimmed, expected, atol=1e-6)


@pytest.mark.parametrize("value, fragment", [("5", "5 % is 0.05"), ("-0.1", "[0, 0.5]"), ("nan", "headroom")])
def test_cli_correct_and_demo_refuse_a_bad_headroom_in_one_line(panel_files, value, fragment):
    proc = run("correct", "--image", panel_files / "view.png", "--defects", panel_files / "map.json",
               "--geometry", panel_files / "small.toml", "--headroom", value, "--out", panel_files / "bad",
               check=False)
    _one_error_line(proc, "headroom", fragment)
    assert not (panel_files / "bad").exists()  # refused before any work
    proc = run("demo", "--headroom", value, "--out", panel_files / "bad_demo", check=False)
    _one_error_line(proc, "headroom", fragment)
