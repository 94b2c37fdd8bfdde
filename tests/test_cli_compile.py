"""``defectfix compile`` end to end: real subprocesses, real files, checked against the library."""

import json

import numpy as np
import pytest
import scipy.sparse as sp

from defectfix.compiled import CompiledCorrection, compile_correction
from defectfix.defects import DefectMap
from defectfix.optics import DisplayGeometry
from defectfix.pupils import projection_for

from conftest import run_cli


run = run_cli


@pytest.fixture(scope="module")
def panel(tmp_path_factory):
    root = tmp_path_factory.mktemp("compile")
    geometry = DisplayGeometry.prototype().replace(display_width_px=160, display_height_px=90, name="small")
    geometry.to_file(root / "small.toml")
    defects = DefectMap.simulate(160, 90, density_multiplier=100, seed=1)
    defects.write(root / "map.json")
    DefectMap.simulate(320, 180, density_multiplier=100, seed=1).write(root / "big.json")
    return root, geometry, defects


def test_compile_writes_the_operator_and_its_summary(panel):
    root, geometry, defects = panel
    proc = run("compile", "--defects", root / "map.json", "--geometry", root / "small.toml", "--hops", 6,
               "--tolerance", 1e-5, "--test-images", "astronaut,coffee", "--out", root / "panel.dfc", "--json")
    printed = json.loads(proc.stdout)
    summary = json.loads((root / "panel.dfc.json").read_text())
    assert printed["nnz"] == summary["nnz"]
    loaded = CompiledCorrection.load(root / "panel.dfc", panel_shape=(90, 160))
    # The file holds what the library compiles for the same P and options, as its default table.
    projection = projection_for(geometry, "center")
    expected = compile_correction(projection, defects, hops=6, tolerance=1e-5)
    table = CompiledCorrection.load(expected.save(root / "library.dfc"))
    assert expected.nnz == summary["nnz"] and loaded.hops == 6 and loaded.tolerance == 1e-5
    assert loaded.nnz == table.nnz == summary["file_nnz"]
    frame = np.random.default_rng(0).random((90, 160, 3)).astype(np.float32)
    np.testing.assert_array_equal(loaded.apply(frame), table.apply(frame))
    # Size against the bytes of P (its CSR arrays), as the summary says.
    P = sp.csr_array(projection.matrix)
    assert summary["p_bytes"] == P.data.nbytes + P.indices.nbytes + P.indptr.nbytes
    assert summary["size_vs_p"] == pytest.approx(expected.nbytes / summary["p_bytes"])
    assert summary["file_bytes"] == (root / "panel.dfc").stat().st_size
    assert summary["defective_subpixels"] == int(defects.fixed_mask.sum())
    # PSNR per test image for the compiled step alone and with 2 SART iterations after it.
    assert set(summary["psnr_db"]) == {"astronaut", "coffee"}
    for scores in summary["psnr_db"].values():
        assert set(scores) == {"defective", "compiled + 0", "compiled + 2"}
        assert scores["compiled + 0"] > scores["defective"] + 3


def test_compile_for_an_eye_box_without_scores(panel):
    root, _, _ = panel
    proc = run("compile", "--defects", root / "map.json", "--geometry", root / "small.toml", "--hops", 3,
               "--pupils", "grid:2x2", "--test-images", "none", "--out", root / "eyebox.npz",
               "--format", "npz")  # the float32 archive, on request
    assert "entries" in proc.stdout
    summary = json.loads((root / "eyebox.npz.json").read_text())
    assert "psnr_db" not in summary and summary["file_nnz"] == summary["nnz"]
    loaded = CompiledCorrection.load(root / "eyebox.npz")
    assert loaded.operator_shape[0] == 4 * projection_for(
        DisplayGeometry.from_file(root / "small.toml"), "center").matrix.shape[0]


@pytest.mark.parametrize("args, message", [
    (["--defects", "big.json"], "320 x 180"),
    (["--defects", "missing.json"], "missing.json"),
    (["--defects", "map.json", "--hops", "-1"], "hops"),
    (["--defects", "map.json", "--tolerance", "-1"], "tolerance"),
    (["--defects", "map.json", "--radius", "-2"], "radius"),
    (["--defects", "map.json", "--pupils", "grid:2"], "grid"),
    (["--defects", "map.json", "--test-images", "nosuchimage"], "nosuchimage"),
    (["--defects", "map.json", "--bits", "1"], "bits"),
    (["--defects", "map.json", "--block", "-1"], "block"),
    (["--defects", "map.json", "--format", "npz", "--bits", "8"], "npz"),
    (["--defects", "map.json", "--format", "png"], "format"),
])
def test_bad_input_gives_one_line_and_exit_code_2(panel, args, message):
    root, _, _ = panel
    proc = run("compile", *args, "--geometry", "small.toml", "--out", "x.npz", cwd=root, check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("defectfix: error:") and message in lines[0], lines
    assert not (root / "x.npz").exists()
