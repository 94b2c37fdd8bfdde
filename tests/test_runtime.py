"""Runtime bundle and per-frame loop: GLSL resampling -> ONNX SART (warm-started) -> frame.

References: :func:`defectfix.resample.resample_view` for the GL panel (tests/test_glsl.py) and
``solvers.SART`` for the correction. On a static clip, warm start 'previous' with K iterations
per frame is SART continued: after F frames it equals F*K iterations from the first m0.
"""

import json
import subprocess
import sys
import textwrap

import imageio.v3 as iio
import numpy as np
import pytest

import solvers
from defectfix.pipeline import solver_operator
from defectfix.defects import DefectMap
from defectfix.errors import ImageError
from defectfix.deploy import export_sart, write_bundle
from defectfix.deploy import shader_source
from defectfix.projection import build_projection
from defectfix.resample import resample_view
from defectfix.deploy import BundleError, FrameLoop, load_bundle, read_frames, run_runtime

from conftest import smooth_view
from test_glsl import gl_context  # noqa: F401  (the EGL context fixture: fails where EGL exists)

ITERATIONS = 2


@pytest.fixture(scope="module")
def defects():
    return DefectMap.simulate(160, 90, density_multiplier=100, seed=3)


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory, small_geometry, defects):
    out = tmp_path_factory.mktemp("bundle")
    write_bundle(small_geometry, defects, out, iterations=ITERATIONS)
    return out


def _view(shift=0):
    return np.roll(smooth_view(144, 256), shift, axis=1)


def _sart(geometry, defects, m0, iterations):
    projection = build_projection(geometry)
    problem = solvers.Problem(solver_operator(projection), projection.matrix @ m0.reshape(-1, 3),
                              defects.fixed_mask.reshape(-1, 3), defects.fixed_values.reshape(-1, 3))
    return solvers.SART(max_iter=iterations, tol=0.0).run(problem, x0=m0.reshape(-1, 3)).x.reshape(m0.shape)


def test_bundle_holds_models_shaders_uniforms_and_readme(bundle_dir, small_geometry):
    names = {p.relative_to(bundle_dir).as_posix() for p in bundle_dir.rglob("*") if p.is_file()}
    assert names == {"sart.onnx", "project.onnx", "uniforms.json", "README.md", "geometry.toml",
                     "defects.json", "shaders/fullscreen.vert", "shaders/resample.frag",
                     "shaders/antialias.frag", "shaders/resample_box2d.frag"}
    for name in ("fullscreen.vert", "resample.frag", "antialias.frag", "resample_box2d.frag"):
        text = (bundle_dir / "shaders" / name).read_text()
        assert text == shader_source(name) and "#include" not in text
    manifest = json.loads((bundle_dir / "uniforms.json").read_text())
    resample = manifest["uniforms"]["resample"]
    assert resample["microlensPitch"] == {"type": "float", "value": 1.0, "unit": "mm",
                                          "description": "[w_l] lens pitch"}
    assert resample["screenDistance"]["value"] == pytest.approx(small_geometry.screen_distance)
    assert resample["displayResolution"]["value"] == [160, 90]
    for entry in [*resample.values(), *manifest["uniforms"]["antialias"].values()]:
        assert {"type", "value", "unit", "description"} <= set(entry)
    readme = (bundle_dir / "README.md").read_text()
    for word in ("sart.onnx", "project.onnx", "uniforms.json", "resample.frag", "antialias.frag"):
        assert word in readme
    bundle = load_bundle(bundle_dir)
    assert bundle.iterations == ITERATIONS and bundle.panel_shape == (90, 160)
    assert bundle.sart.metadata["geometry_sha256"] == manifest["geometry_sha256"]
    assert bundle.sart.metadata["opset"] == "17"


def test_first_frame_is_the_gl_panel_corrected_by_sart(gl_context, bundle_dir, small_geometry, defects):
    loop = FrameLoop(bundle_dir, context=gl_context)
    with loop:
        result = loop.process(_view())
    assert np.abs(result.panel - resample_view(_view(), small_geometry)).max() <= 1 / 255
    expected = _sart(small_geometry, defects, result.panel, ITERATIONS)
    assert np.abs(result.corrected - expected).max() <= 1e-5
    assert result.psnr_db["corrected"] > result.psnr_db["uncorrected"] + 3
    assert set(result.timings_ms) == {"resample", "sart", "total"}


def test_warm_start_continues_sart_across_a_static_clip(gl_context, bundle_dir, small_geometry, defects):
    frames = 3
    with FrameLoop(bundle_dir, warm_start="previous", context=gl_context) as loop:
        results = [loop.process(_view()) for _ in range(frames)]
        corrected = results[-1].corrected.copy()
        m0 = results[0].panel.copy()
    psnr = [r.psnr_db["corrected"] for r in results]
    assert psnr[0] < psnr[1] < psnr[2]
    expected = _sart(small_geometry, defects, m0, frames * ITERATIONS)
    assert np.abs(corrected - expected).max() <= 1e-5
    with FrameLoop(bundle_dir, warm_start="shift", context=gl_context) as loop:
        shifted = [loop.process(_view()) for _ in range(frames)][-1].corrected
    assert np.abs(shifted - corrected).max() <= 1e-6  # same content: m0 + (m_hat - m0) = m_hat
    with FrameLoop(bundle_dir, warm_start="none", context=gl_context) as loop:
        cold = [loop.process(_view()).corrected.copy() for _ in range(2)]
    assert np.array_equal(cold[0], cold[1])


def test_shift_warm_start_converges_on_a_moving_clip(gl_context, bundle_dir):
    clip = [_view(3 * i) for i in range(5)]
    psnr = {}
    for warm_start in ("shift", "none"):
        report = run_runtime(bundle_dir, clip, warm_start=warm_start, antialias="none")
        psnr[warm_start] = [row["psnr_corrected_db"] for row in report.frames]
        assert report.summary()["frames"] == 5 and report.summary()["fps"] > 0
        assert report.warm_start == warm_start
    assert psnr["shift"][0] == pytest.approx(psnr["none"][0])  # the first frame starts cold
    assert all(a < b for a, b in zip(psnr["shift"], psnr["shift"][1:]))
    assert psnr["shift"][-1] > psnr["none"][-1] + 1


def test_runtime_path_imports_no_torch(bundle_dir, tmp_path, gl_context):
    np.save(tmp_path / "clip.npy", np.stack([(_view(2 * i) * 255).astype(np.uint8) for i in range(2)]))
    script = textwrap.dedent(f"""
        import json, sys

        class NoTorch:  # as if torch were not installed: every 'import torch' fails
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] == "torch":
                    raise ImportError("torch is not installed here")

        sys.meta_path.insert(0, NoTorch())
        from defectfix.deploy import run_runtime
        report = run_runtime({str(bundle_dir)!r}, {str(tmp_path / "clip.npy")!r}, measure=True)
        loaded = [name for name in ("torch", "onnx", "solvers", "defectfix.export",
                                    "defectfix.projection") if sys.modules.get(name) is not None]
        try:
            import torch
            blocked = False
        except ImportError:
            blocked = True
        print(json.dumps({{"frames": len(report.frames), "loaded": loaded, "blocked": blocked}}))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    answer = json.loads(done.stdout.strip().splitlines()[-1])
    assert answer == {"frames": 2, "loaded": [], "blocked": True}


def test_load_bundle_rejects_mismatched_or_missing_parts(tmp_path, bundle_dir, small_geometry, defects):
    with pytest.raises(BundleError, match="uniforms.json"):
        load_bundle(tmp_path)
    copy = tmp_path / "copy"
    copy.mkdir()
    for path in bundle_dir.iterdir():
        if path.is_file():
            (copy / path.name).write_bytes(path.read_bytes())
    manifest = json.loads((copy / "uniforms.json").read_text())
    manifest["defects_sha256"] = "0" * 64
    (copy / "uniforms.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="another defects"):
        load_bundle(copy)
    export_sart(small_geometry, defects, bundle_dir / "retina.onnx", target="retina")
    with pytest.raises(BundleError, match="panel target"):
        load_bundle(bundle_dir, model="retina.onnx")
    (bundle_dir / "retina.onnx").unlink()
    with pytest.raises(BundleError, match="no model"):
        load_bundle(bundle_dir, model="missing.onnx")


def test_read_frames_from_folders_patterns_arrays_and_gifs(tmp_path):
    frames = [(_view(5 * i)[:40, :60] * 255).astype(np.uint8) for i in range(3)]
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(frames):
        iio.imwrite(folder / f"f{i:02d}.png", frame)
    (folder / "notes.txt").write_text("not a frame")
    read = list(read_frames(folder))
    assert len(read) == 3 and all(np.array_equal(a, b) for a, b in zip(read, frames))
    assert read[0].dtype == np.uint8
    assert len(list(read_frames(str(folder / "*.png"), max_frames=2))) == 2
    np.save(tmp_path / "one.npy", frames[0].astype(np.float32) / 255)
    (single,) = read_frames(tmp_path / "one.npy")
    assert single.dtype == np.float32 and single.shape == (40, 60, 3)
    iio.imwrite(tmp_path / "clip.gif", np.stack(frames), loop=0)
    assert len(list(read_frames(tmp_path / "clip.gif"))) == 3
    with pytest.raises(ImageError, match="no frames"):
        list(read_frames(tmp_path / "missing.mp4"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImageError, match="no image files"):
        list(read_frames(tmp_path / "empty"))


def test_bundle_and_runtime_commands(tmp_path, small_geometry, defects, gl_context):
    from typer.testing import CliRunner

    from defectfix.cli import app

    small_geometry.to_file(tmp_path / "g.toml")
    defects.write(tmp_path / "d.json")
    runner = CliRunner()
    made = runner.invoke(app, ["bundle", "--geometry", str(tmp_path / "g.toml"), "--defects",
                               str(tmp_path / "d.json"), "--iterations", "1", "--out", str(tmp_path / "b")])
    assert made.exit_code == 0, made.output
    for i in range(3):
        iio.imwrite(tmp_path / f"f{i}.png", (_view(4 * i) * 255).astype(np.uint8))
    ran = runner.invoke(app, ["runtime", str(tmp_path / "b"), "--frames", str(tmp_path / "f*.png"),
                              "--antialias", "none", "--out", str(tmp_path / "o"), "--json"])
    assert ran.exit_code == 0, ran.output
    answer = json.loads(ran.output)
    assert answer["summary"]["iterations"] == 1 and len(answer["frames"]) == 3
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "frame_00000.png", "frame_00001.png", "frame_00002.png", "runtime.json"]
    table = runner.invoke(app, ["runtime", str(tmp_path / "b"), "--frames", str(tmp_path / "f*.png"),
                                "--max-frames", "2", "--no-measure"])
    assert table.exit_code == 0 and "frames per second" in table.output


def test_runtime_benchmark_writes_its_tables(tmp_path, small_geometry, gl_context):
    from defectfix.bench.runtime import run_runtime_benchmark

    results = run_runtime_benchmark(tmp_path, geometry=small_geometry, view_shape=(72, 128), frames=2,
                                    repeats=1, calls=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "runtime.csv", "runtime.md", "runtime_psnr.csv", "runtime_psnr.png"]
    text = (tmp_path / "runtime.md").read_text()
    for heading in ("SART step", "Runtime loop", "Warm starts", "Figure S.7"):
        assert heading in text
    assert set(results["gl_ms"]) == {"none", "separable", "single_pass"}
    assert {k for k, _, _ in results["loop"]} == {1, 3, 5}
