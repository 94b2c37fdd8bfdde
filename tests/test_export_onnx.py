"""ONNX export of SART: onnxruntime against the project's own kernel (solvers.SART).

Reference: ``solvers.SART(max_iter=K, tol=0).run(problem, x0=x)`` (eq. S.5/S.6 with fixing and
clamping; tests/test_solvers_sart.py checks it against a dense transcription), on the
prototype's P and on random problems, including repeated indices: a pixel that many rays reach
(a column with many entries) and CSR rows that store the same column twice.
"""

import json
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import scipy.sparse as sp

import solvers
from defectfix.pipeline import solver_operator
from defectfix.defects import DefectMap
from defectfix.errors import DefectMapError
from defectfix.deploy import (
    DEFAULT_OPSET,
    METADATA_PREFIX,
    ExportError,
    defects_sha256,
    export_sart,
    gather_layout,
    geometry_sha256,
    projection_model,
    sart_model,
    save_model,
)

TOLERANCE = 1e-5
#: The graph may use only these: gathers with reductions and elementwise ops.
ALLOWED_OPS = {"Reshape", "GatherElements", "Mul", "ReduceSum", "Sub", "Min", "Max", "Concat", "Clip"}


def _session(model):
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


def _metadata(model):
    return {p.key[len(METADATA_PREFIX):]: p.value for p in model.metadata_props}


def _random_problem(seed, *, H=7, W=9, My=6, Mx=8, density=0.15, heavy_column=True, duplicates=True):
    """A random P with an empty row, an empty column, a pixel in most rows and stored duplicates."""
    rng = np.random.default_rng(seed)
    N, M = H * W, My * Mx
    dense = np.where(rng.random((M, N)) < density, rng.random((M, N)), 0.0).astype(np.float32)
    dense[3] = 0.0          # a retinal sample no ray reaches
    dense[:, 5] = 0.0       # a pixel no ray leaves
    if heavy_column:
        dense[rng.random(M) < 0.8, 11] = 0.3  # many rays into one pixel
    csr = sp.csr_array(dense)
    if duplicates:  # split every entry of row 0 and 1 into two stored halves of one column
        rows = []
        for m in range(M):
            cols, vals = csr.indices[csr.indptr[m]:csr.indptr[m + 1]], csr.data[csr.indptr[m]:csr.indptr[m + 1]]
            if m < 2:
                cols, vals = np.repeat(cols, 2), np.repeat(vals / 2, 2)
            rows.append((cols, vals))
        indptr = np.cumsum([0] + [len(c) for c, _ in rows])
        csr = sp.csr_array((np.concatenate([v for _, v in rows]), np.concatenate([c for c, _ in rows]),
                            indptr), shape=(M, N))
        assert not csr.has_canonical_format
    mask = rng.random((H, W, 3)) < 0.1
    values = (rng.random((H, W, 3)) < 0.5).astype(np.float32)
    x = (rng.random((H, W, 3)) * 1.4 - 0.2).astype(np.float32)  # outside the bounds, too
    target = rng.random((My, Mx, 3)).astype(np.float32)
    return csr, mask, values, x, target


def _sart_reference(matrix, target_rows, mask, values, x, **options):
    H, W, C = mask.shape
    problem = solvers.Problem(matrix, target_rows, mask.reshape(-1, C), values.reshape(-1, C))
    iterations = options.pop("iterations")
    result = solvers.SART(max_iter=iterations, tol=0.0, **options).run(problem, x0=x.reshape(-1, C))
    return result.x.reshape(H, W, C)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("iterations, weights, relaxation", [(1, "full", 1.0), (3, "full", 0.7),
                                                             (2, "free", 1.3)])
def test_onnx_equals_sart_on_random_problems(seed, iterations, weights, relaxation):
    P, mask, values, x, target = _random_problem(seed)
    model = sart_model(P, panel_shape=(7, 9), retina_shape=(6, 8), fixed_mask=mask, fixed_values=values,
                       iterations=iterations, weights=weights, relaxation=relaxation)
    out = _session(model).run(None, {"panel": x, "target": target})[0]
    reference = _sart_reference(P, target.reshape(-1, 3), mask, values, x, iterations=iterations,
                                weights=weights, relaxation=relaxation)
    assert out.shape == (7, 9, 3) and out.dtype == np.float32
    assert np.abs(out - reference).max() <= TOLERANCE
    assert np.all(out[mask] == values[mask])
    assert np.all((out >= 0) & (out <= 1))


def test_onnx_panel_target_is_the_retina_of_the_panel():
    P, mask, values, x, _ = _random_problem(4)
    m0 = np.random.default_rng(5).random((7, 9, 3)).astype(np.float32)
    model = sart_model(P, panel_shape=(7, 9), retina_shape=(6, 8), fixed_mask=mask,
                       fixed_values=values, iterations=2, target="panel")
    out = _session(model).run(None, {"panel": x, "target": m0})[0]
    reference = _sart_reference(P, P @ m0.reshape(-1, 3), mask, values, x, iterations=2)
    assert np.abs(out - reference).max() <= TOLERANCE


def test_onnx_equals_sart_on_the_prototype(prototype, prototype_projection):
    defects = DefectMap.simulate(prototype.display_width_px, prototype.display_height_px,
                                 density_multiplier=10, seed=0)
    rng = np.random.default_rng(0)
    m0 = rng.random((720, 1280, 3)).astype(np.float32)
    start = np.clip(m0 + rng.normal(0, 0.05, m0.shape), 0, 1).astype(np.float32)
    model = sart_model(prototype_projection.matrix, panel_shape=(720, 1280),
                       retina_shape=prototype_projection.retina_shape, fixed_mask=defects.fixed_mask,
                       fixed_values=defects.fixed_values, iterations=2, target="panel")
    onnx.checker.check_model(model, full_check=True)
    out = _session(model).run(None, {"panel": start, "target": m0})[0]
    problem = solvers.Problem(solver_operator(prototype_projection),
                              prototype_projection.matrix @ m0.reshape(-1, 3),
                              defects.fixed_mask.reshape(-1, 3), defects.fixed_values.reshape(-1, 3))
    reference = solvers.SART(max_iter=2, tol=0.0).run(problem, x0=start.reshape(-1, 3)).x
    assert np.abs(out.reshape(-1, 3) - reference).max() <= TOLERANCE
    assert np.abs(out - start).max() > 1e-3  # it did change the panel


def test_graph_has_only_gathers_and_elementwise_ops(prototype_projection):
    P = prototype_projection.matrix
    M, N = P.shape
    mask = np.zeros((720, 1280, 3), bool)
    mask[10, 10] = True
    model = sart_model(P, panel_shape=(720, 1280), retina_shape=prototype_projection.retina_shape,
                       fixed_mask=mask, fixed_values=np.zeros(mask.shape, np.float32), iterations=2)
    ops = {node.op_type for node in model.graph.node}
    assert ops <= ALLOWED_OPS, ops - ALLOWED_OPS
    assert not model.graph.sparse_initializer
    sizes = [int(np.prod(t.dims)) for t in model.graph.initializer]
    # index tables of P and P^T (3 channels, padded) and per-pixel tables: O(nnz + N), no M x N
    assert sum(sizes) < 3 * (2 * 1.5 * P.nnz + 3 * N)
    assert all(tuple(t.dims) != (M, N) for t in model.graph.initializer)
    # the tables are shared by the unrolled iterations: a second iteration adds no initializer
    one = sart_model(P, panel_shape=(720, 1280), retina_shape=prototype_projection.retina_shape,
                     fixed_mask=mask, fixed_values=np.zeros(mask.shape, np.float32), iterations=1)
    assert len(one.graph.initializer) == len(model.graph.initializer)


def test_exported_model_passes_the_checker_and_carries_metadata(tmp_path, small_geometry):
    defects = DefectMap.simulate(160, 90, density_multiplier=100, seed=1)
    result = export_sart(small_geometry, defects, tmp_path / "sart.onnx", iterations=3,
                         projection_path=tmp_path / "project.onnx")
    assert [p.name for p in result.files] == ["sart.onnx", "project.onnx"]
    for path in result.files:
        onnx.checker.check_model(str(path), full_check=True)
        model = onnx.load(str(path))
        meta = _metadata(model)
        assert meta["geometry_sha256"] == geometry_sha256(small_geometry)
        assert meta["defects_sha256"] == defects_sha256(defects.fixed_mask, defects.fixed_values)
        assert meta["opset"] == str(DEFAULT_OPSET) == str(model.opset_import[0].version)
        assert json.loads(meta["panel_shape"]) == [90, 160, 3]
        assert model.producer_name == "defectfix"
    sart_meta = _metadata(onnx.load(str(tmp_path / "sart.onnx")))
    assert sart_meta["iterations"] == "3" and sart_meta["target"] == "retina"
    assert int(sart_meta["fixed_subpixels"]) == int(defects.fixed_mask.sum())


def test_hashes_follow_content_not_names_or_files(tmp_path, small_geometry):
    assert geometry_sha256(small_geometry) == geometry_sha256(small_geometry.replace(name="other"))
    assert geometry_sha256(small_geometry) != geometry_sha256(small_geometry.replace(eye_relief_mm=25.0))
    defects = DefectMap.simulate(160, 90, density_multiplier=100, seed=1)
    defects.write(tmp_path / "d.csv")
    again = DefectMap.read(tmp_path / "d.csv", width=160, height=90)
    digest = defects_sha256(defects.fixed_mask, defects.fixed_values)
    assert defects_sha256(again.fixed_mask, again.fixed_values) == digest
    other = DefectMap.simulate(160, 90, density_multiplier=100, seed=2)
    assert defects_sha256(other.fixed_mask, other.fixed_values) != digest


def test_external_data_loads_from_another_working_directory(tmp_path, monkeypatch):
    P, mask, values, x, target = _random_problem(6, H=20, W=24, My=16, Mx=20, density=0.05)
    model = sart_model(P, panel_shape=(20, 24), retina_shape=(16, 20), fixed_mask=mask,
                       fixed_values=values, iterations=2)
    expected = _session(model).run(None, {"panel": x, "target": target})[0]
    folder = tmp_path / "made"
    files = save_model(model, folder / "sart.onnx", external_data_threshold_bytes=1000)
    assert [f.name for f in files] == ["sart.onnx", "sart.onnx.data"]
    data_size = files[1].stat().st_size
    assert files[0].stat().st_size < data_size
    # saving again replaces the data file rather than appending to it
    save_model(sart_model(P, panel_shape=(20, 24), retina_shape=(16, 20), fixed_mask=mask,
                          fixed_values=values, iterations=2),
               folder / "sart.onnx", external_data_threshold_bytes=1000)
    assert files[1].stat().st_size == data_size
    moved = tmp_path / "elsewhere" / "bundle"
    shutil.copytree(folder, moved)
    shutil.rmtree(folder)
    other = tmp_path / "cwd"
    other.mkdir()
    monkeypatch.chdir(other)
    onnx.checker.check_model(str(moved / "sart.onnx"))
    session = ort.InferenceSession(str(moved / "sart.onnx"), providers=["CPUExecutionProvider"])
    assert np.array_equal(session.run(None, {"panel": x, "target": target})[0], expected)
    # below the threshold the model is one file (``model`` now points to its data file: the
    # external save moved its tensors out, so save a fresh one)
    inline = save_model(sart_model(P, panel_shape=(20, 24), retina_shape=(16, 20), fixed_mask=mask,
                                   fixed_values=values, iterations=2), tmp_path / "inline.onnx")
    assert [f.name for f in inline] == ["inline.onnx"]


def test_projection_model_is_p_times_m(small_geometry):
    from defectfix.projection import build_projection

    projection = build_projection(small_geometry)
    model = projection_model(projection.matrix, panel_shape=(90, 160), retina_shape=projection.retina_shape)
    onnx.checker.check_model(model, full_check=True)
    panel = np.random.default_rng(0).random((90, 160, 3)).astype(np.float32)
    out = _session(model).run(None, {"panel": panel})[0]
    assert np.abs(out - projection.retina_image(panel)).max() < 1e-5
    assert {n.op_type for n in model.graph.node} <= ALLOWED_OPS | {"Transpose"}


@pytest.mark.parametrize("growth", [1.25, 1.5, 3.0])
def test_gather_layout_reproduces_the_product_with_bounded_padding(growth):
    P, *_ = _random_problem(3, density=0.4)
    layout = gather_layout(P, growth=growth)
    x = np.random.default_rng(1).random((P.shape[1], 3)).astype(np.float32)
    full = P @ x
    assert np.allclose(layout.apply(x), full[layout.lines], atol=1e-6)
    nonempty = np.flatnonzero(np.diff(P.indptr))
    assert np.array_equal(np.sort(layout.lines), nonempty)
    for index in layout.index:
        assert index.dtype == np.int32
    counts = np.diff(P.indptr)[layout.lines]
    widths = np.concatenate([np.full(i.shape[0], i.shape[1]) for i in layout.index])
    assert np.all(widths >= counts) and np.all(widths < growth * counts + 1)
    with pytest.raises(ExportError, match="growth"):
        gather_layout(P, growth=1.0)


def test_bad_requests_raise():
    P, mask, values, _, _ = _random_problem(0)
    kwargs = dict(panel_shape=(7, 9), retina_shape=(6, 8), fixed_mask=mask, fixed_values=values)
    with pytest.raises(ExportError, match="iterations"):
        sart_model(P, iterations=0, **kwargs)
    with pytest.raises(ExportError, match="weights"):
        sart_model(P, weights="half", **kwargs)
    with pytest.raises(ExportError, match="target"):
        sart_model(P, target="view", **kwargs)
    with pytest.raises(ExportError, match="relaxation"):
        sart_model(P, relaxation=2.0, **kwargs)
    with pytest.raises(ExportError, match="opset"):
        sart_model(P, opset=11, **kwargs)
    with pytest.raises(ExportError, match="need"):
        sart_model(P, **{**kwargs, "panel_shape": (9, 9)})
    with pytest.raises(ExportError, match="fixed_mask"):
        sart_model(P, **{**kwargs, "fixed_mask": mask[:, :, :1].repeat(3, 0)})
    with pytest.raises(ExportError, match="sparse"):
        sart_model(P.toarray(), **kwargs)
    with pytest.raises(ExportError, match="bounds"):
        sart_model(P, **{**kwargs, "fixed_values": np.full(values.shape, 2.0, np.float32)})


def test_export_rejects_a_map_for_another_panel(tmp_path, small_geometry):
    with pytest.raises(DefectMapError, match="160 x 90"):
        export_sart(small_geometry, DefectMap(100, 50), tmp_path / "sart.onnx")


def test_export_onnx_command(tmp_path, small_geometry):
    from typer.testing import CliRunner

    from defectfix.cli import app

    small_geometry.to_file(tmp_path / "g.toml")
    DefectMap.simulate(160, 90, density_multiplier=100, seed=0).write(tmp_path / "d.json")
    result = CliRunner().invoke(app, ["export-onnx", "--geometry", str(tmp_path / "g.toml"),
                                      "--defects", str(tmp_path / "d.json"), "--iterations", "2",
                                      "--pupil-offset", "0.5", "0", "--out", str(tmp_path / "s.onnx")])
    assert result.exit_code == 0, result.output
    assert "2 SART iteration(s)" in " ".join(result.output.split())
    meta = _metadata(onnx.load(str(tmp_path / "s.onnx")))
    assert json.loads(meta["pupil_offset_mm"]) == [0.5, 0.0]


@pytest.mark.parametrize("pupils", ["0.5,0", [(0.5, 0.0)], (0.5, 0.0), np.array([[0.5, 0.0]])])
def test_export_takes_one_pupil_in_every_form_the_cli_takes(tmp_path, small_geometry, pupils):
    defects = DefectMap.simulate(160, 90, density_multiplier=100, seed=0)
    result = export_sart(small_geometry, defects, tmp_path / "sart.onnx", pupils=pupils)
    assert json.loads(result.metadata["pupil_offset_mm"]) == [0.5, 0.0]
    assert result.projection.sampling.pupil_offset_mm == pytest.approx((0.5, 0.0))


def test_export_refuses_an_eye_box_of_pupils_and_says_why(tmp_path, small_geometry):
    from defectfix.errors import ProjectionError
    from defectfix.pupils import projection_for

    defects = DefectMap.simulate(160, 90, density_multiplier=100, seed=0)
    for pupils in ("grid:2x2", 4, [(0.0, 0.0), (0.5, 0.0)]):
        with pytest.raises(ExportError, match="one pupil position"):
            export_sart(small_geometry, defects, tmp_path / "sart.onnx", pupils=pupils)
    stacked = projection_for(small_geometry, [(0.0, 0.0), (0.5, 0.0)])
    with pytest.raises(ExportError, match="one pupil position"):
        export_sart(small_geometry, defects, tmp_path / "sart.onnx", projection=stacked)
    with pytest.raises(ProjectionError):
        export_sart(small_geometry, defects, tmp_path / "sart.onnx", pupils="grid:2x3")
    assert not (tmp_path / "sart.onnx").exists()
