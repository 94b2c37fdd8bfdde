"""The batch's per-panel compiled correction (defectfix.batch.compiled, ``batch --compiled``).

Oracle: each panel's operator file equals :func:`defectfix.compile_correction` for the batch's P
and that panel's map, computed here; the summary's and the CSV's sizes are that file's.
"""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from defectfix.batch import BatchSettings, load_views
from defectfix.batch.compiled import compile_lot
from defectfix.batch.jobs import discover_maps
from defectfix.compiled import CompiledCorrection, compile_correction
from defectfix.defects import DefectMap


@pytest.fixture
def lot(tmp_path, small_geometry):
    folder = tmp_path / "lot"
    folder.mkdir()
    maps = {"p1": DefectMap.simulate(160, 90, density_multiplier=30, seed=1),
            "p2": DefectMap.simulate(160, 90, density_multiplier=10, seed=2)}
    for name, defects in maps.items():
        defects.write(folder / f"{name}.json")
    DefectMap.simulate(320, 180, density_multiplier=10, seed=3).write(folder / "wrong.json")
    return folder, maps


def test_every_panel_gets_its_operator_and_a_row(lot, small_geometry, tmp_path):
    folder, maps = lot
    settings = BatchSettings(geometry=small_geometry)
    views = load_views(test_images="astronaut", geometry=small_geometry)
    projection = settings.build_projection(None)
    out = tmp_path / "out"
    rows = compile_lot(discover_maps(folder), settings, views, out, projection, options={"hops": 8})
    by_panel = {r["panel"]: r for r in rows}
    assert by_panel["wrong"]["status"] == "error" and "320 x 180" in by_panel["wrong"]["error"]
    frame = np.random.default_rng(0).random((90, 160, 3)).astype(np.float32)
    for name, defects in maps.items():
        row = by_panel[name]
        loaded = CompiledCorrection.load(out / "panels" / name / "compiled.dfc", panel_shape=(90, 160))
        compiled = compile_correction(projection, defects, hops=8)
        expected = CompiledCorrection.load(compiled.save(tmp_path / f"{name}.dfc"))  # the default table
        assert row["status"] == "ok" and row["nnz"] == compiled.nnz and loaded.nnz == expected.nnz
        np.testing.assert_array_equal(loaded.apply(frame), expected.apply(frame))
        summary = json.loads((out / "panels" / name / "compiled.dfc.json").read_text())
        assert summary["panel"] == name and summary["nnz"] == row["nnz"]
        assert row["file_megabytes"] == (out / "panels" / name / "compiled.dfc").stat().st_size / 1e6
        assert row["psnr_astronaut_compiled_0"] > row["psnr_astronaut_defective"] + 3
    with open(out / "compiled.csv") as handle:
        table = list(csv.DictReader(handle))
    assert [r["panel"] for r in table] == [r["panel"] for r in rows]

    # Resume: the same inputs keep the files; other options compile again.
    before = os.stat(out / "panels" / "p1" / "compiled.dfc").st_mtime_ns
    again = compile_lot(discover_maps(folder), settings, views, out, projection, options={"hops": 8})
    assert all(r["resumed"] for r in again if r["status"] == "ok")
    assert os.stat(out / "panels" / "p1" / "compiled.dfc").st_mtime_ns == before
    other = compile_lot(discover_maps(folder), settings, views, out, projection, options={"hops": 5})
    assert not any(r["resumed"] for r in other)
    assert CompiledCorrection.load(out / "panels" / "p1" / "compiled.dfc").hops == 5


def test_batch_command_with_compiled(lot, small_geometry, tmp_path):
    folder, maps = lot
    (folder / "wrong.json").unlink()
    small_geometry.to_file(tmp_path / "small.toml")
    proc = subprocess.run([sys.executable, "-m", "defectfix", "batch", str(folder), "--geometry",
                           str(tmp_path / "small.toml"), "--test-images", "coffee", "--iterations", "2", "--serial",
                           "--compiled", "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "COLUMNS": "200"})
    assert proc.returncode == 0, proc.stderr
    assert "compiled.csv" in proc.stdout
    with open(tmp_path / "out" / "compiled.csv") as handle:
        table = {r["panel"]: r for r in csv.DictReader(handle)}
    assert set(table) == set(maps)
    for name, defects in maps.items():
        summary = json.loads((tmp_path / "out" / "panels" / name / "compiled.dfc.json").read_text())
        assert summary["defective_subpixels"] == int(defects.fixed_mask.sum()) == int(table[name]["defective_subpixels"])
        assert summary["hops"] == 30 and set(summary["psnr_db"]) == {"coffee"}
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["timings"]["compiled_s"] > 0
