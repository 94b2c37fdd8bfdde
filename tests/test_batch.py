"""defectfix batch: discovery, yield rule, identical results across backends, kill and resume."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from defectfix.batch import (
    BatchSettings,
    MapSource,
    YieldRule,
    discover_maps,
    load_views,
    run_batch,
    stable_metrics,
)
from defectfix.defects import DefectMap
from defectfix.errors import DefectfixError
from spec_helpers import fixed_sart
from defectfix.spec import CorrectionSpec

ITERATIONS = 5
GOOD_MAPS = 6


@pytest.fixture(scope="module")
def lot(tmp_path_factory, small_geometry):
    """A small lot: 6 good maps (JSON, CSV and PNG), one malformed, a small geometry and view."""
    from skimage.io import imsave

    root = tmp_path_factory.mktemp("lot")
    maps = root / "maps"
    maps.mkdir()
    width, height = small_geometry.display_width_px, small_geometry.display_height_px
    for i in range(GOOD_MAPS):
        suffix = ("json", "csv", "png")[i % 3]
        DefectMap.simulate(width, height, density_multiplier=20 * (i + 1), seed=i).write(maps / f"panel{i}.{suffix}")
    (maps / "broken.json").write_text('{"width": 160, "height": ')
    (maps / "notes.txt").write_text("not a map: ignored when discovering a directory")
    geometry_file = root / "small.toml"
    small_geometry.to_file(geometry_file)
    # a small smooth view keeps the eq. S.2 prefilter cheap
    v, u = np.meshgrid(np.linspace(0, 1, 54), np.linspace(0, 1, 96), indexing="ij")
    view = np.stack([0.5 + 0.3 * np.cos(6 * u + 2 * v), 0.5 + 0.3 * np.sin(4 * u - 5 * v),
                     0.5 + 0.2 * np.cos(9 * u)], axis=-1)
    imsave(root / "view.png", np.rint(view * 255).astype(np.uint8), check_contrast=False)
    return {"root": root, "maps": maps, "geometry_file": geometry_file, "geometry": small_geometry,
            "view_file": root / "view.png"}


@pytest.fixture(scope="module")
def views(lot):
    return load_views(image=lot["view_file"], geometry=lot["geometry"])


@pytest.fixture(scope="module")
def settings(lot):
    return BatchSettings(geometry=lot["geometry"], spec=fixed_sart(ITERATIONS))


@pytest.fixture(scope="module")
def reference(lot, views, settings, tmp_path_factory):
    """The lot run serially in this process: what every other run must reproduce."""
    out = tmp_path_factory.mktemp("serial")
    summary = run_batch(lot["maps"], views, out, settings, backend="serial", rule=YieldRule(40.0))
    return out, summary


def _outputs(out: Path) -> dict:
    """Bytes of every panel's NPY and PNG, its metrics without wall-clock times, its retina.png
    (the report's worst panels: drawn by this process or a worker), summary.csv and the PSNR
    histogram."""
    result = {name: (out / name).read_bytes() for name in ("summary.csv", "psnr_histogram.png")}
    for folder in sorted((out / "panels").glob("*/*")):
        if not (folder / "done.json").exists():
            continue
        name = f"{folder.parent.name}/{folder.name}"
        figure = folder / "retina.png"
        result[name] = (
            (folder / "corrected.npy").read_bytes(),
            (folder / "corrected.png").read_bytes(),
            stable_metrics(json.loads((folder / "metrics.json").read_text())),
            figure.read_bytes() if figure.exists() else None,
        )
    return result


def _assert_same(out: Path, reference_out: Path):
    got, want = _outputs(out), _outputs(reference_out)
    assert sorted(got) == sorted(want)
    for key in want:
        assert got[key] == want[key], f"{key} differs from the serial run"


# -- discovery, views, yield rule -------------------------------------------------------------


def test_discover_directory_glob_and_file(lot):
    from_dir = discover_maps(lot["maps"])
    assert [s.panel for s in from_dir] == ["broken", *(f"panel{i}" for i in range(GOOD_MAPS))]
    from_glob = discover_maps(str(lot["maps"] / "panel*.json"))
    assert [s.panel for s in from_glob] == ["panel0", "panel3"]
    both = discover_maps([lot["maps"], str(lot["maps"] / "panel0.json")])
    assert len(both) == len(from_dir)  # repeats are dropped
    assert discover_maps(lot["maps"] / "notes.txt")[0].panel == "notes"  # an explicit file is taken


def test_discover_makes_panel_names_unique(tmp_path):
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "p.json").write_text("{}")
    (tmp_path / "a" / "p.csv").write_text("")
    names = [s.panel for s in discover_maps(str(tmp_path / "*" / "p.*"))]
    assert len(set(names)) == 3
    assert "p_csv" in names


@pytest.mark.parametrize("inputs, match", [
    ("no/such/dir", "no such defect map"),
    ("no/such/*.json", "no defect maps"),
])
def test_discover_errors(inputs, match):
    with pytest.raises(DefectfixError, match=match):
        discover_maps(inputs)


def test_load_views(lot):
    views = load_views(test_images="astronaut,coffee", geometry=lot["geometry"])
    assert list(views) == ["astronaut", "coffee"]
    aspect = lot["geometry"].display_width_mm / lot["geometry"].display_height_mm
    h, w = views["coffee"].shape[:2]
    assert abs(w / h - aspect) < 0.01
    with pytest.raises(DefectfixError, match="exactly one"):
        load_views(image=lot["view_file"], test_images="all", geometry=lot["geometry"])
    with pytest.raises(DefectfixError, match="unknown test image"):
        load_views(test_images="nope", geometry=lot["geometry"])


def test_yield_rule():
    rule = YieldRule(40.0)
    assert rule.passes(40.0) and rule.passes(None) and not rule.passes(39.99)
    with pytest.raises(DefectfixError, match="finite"):
        YieldRule(float("nan"))


@pytest.mark.parametrize("kwargs, match", [
    ({"backend": "gpu"}, "backend must be one of"),
    ({"backend": "dask"}, "scheduler address"),
])
def test_run_batch_errors(lot, views, settings, tmp_path, kwargs, match):
    with pytest.raises(DefectfixError, match=match):
        run_batch(lot["maps"], views, tmp_path, settings, **kwargs)


# -- the serial run, its summary and report ---------------------------------------------------


def test_summary_reports_yield_and_bad_map(reference, lot):
    out, summary = reference
    assert summary.counts["jobs"] == GOOD_MAPS + 1 and summary.counts["errors"] == 1
    bad = [r for r in summary.records if r["status"] == "error"]
    assert bad[0]["panel"] == "broken" and "broken.json" in bad[0]["error"]
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["panel"] for r in rows] == sorted(r["panel"] for r in rows)
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == GOOD_MAPS
    # correction raises the retinal PSNR of every panel; the yield follows the 40 dB rule
    assert all(float(r["psnr_corrected_db"]) > float(r["psnr_defective_db"]) for r in ok)
    passed_after = sum(float(r["psnr_corrected_db"]) >= 40.0 for r in ok)
    assert summary.yield_after == pytest.approx(passed_after / GOOD_MAPS)
    assert summary.yield_after > summary.yield_before
    markdown = (out / "summary.md").read_text()
    assert "broken" in markdown and "yield" in markdown and "malformed JSON" in markdown
    page = (out / "report.html").read_text()
    assert 'src="psnr_histogram.png"' in page
    worst = min(ok, key=lambda r: float(r["psnr_corrected_db"]))
    assert f'src="panels/{worst["panel"]}/view/retina.png"' in page
    assert (out / "psnr_histogram.png").stat().st_size > 1000
    for folder in (out / "panels").glob("panel*/view"):
        assert {p.name for p in folder.iterdir()} == {"corrected.png", "corrected.npy", "metrics.json",
                                                      "retina.png", "done.json"}
    panel = np.load(out / "panels/panel0/view/corrected.npy")
    assert panel.dtype == np.float32 and panel.shape == (90, 160, 3)


def test_rerun_skips_everything_and_changed_settings_redo(reference, lot, views, settings, tmp_path):
    out, _ = reference
    again = run_batch(lot["maps"], views, out, settings, backend="serial")
    assert again.counts["resumed"] == GOOD_MAPS and again.counts["ran"] == 1  # only the bad map
    assert again.timings["projection_build_s"] >= 0
    # a different rule needs no recomputation; different settings redo every job
    strict = run_batch(lot["maps"], views, out, settings, backend="serial", rule=YieldRule(80.0))
    assert strict.counts["resumed"] == GOOD_MAPS and strict.yield_after == 0.0
    sources = [MapSource("panel0", lot["maps"] / "panel0.json")]
    other = BatchSettings(geometry=lot["geometry"], spec=fixed_sart(ITERATIONS + 1))
    redo = run_batch(sources, views, tmp_path, other, backend="serial")
    assert redo.counts["ran"] == 1
    run_batch(sources, views, tmp_path, settings, backend="serial")
    assert (tmp_path / "panels/panel0/view/corrected.npy").read_bytes() == \
        (out / "panels/panel0/view/corrected.npy").read_bytes()
    # restore the 40 dB summary of the reference directory for the other tests
    run_batch(lot["maps"], views, out, settings, backend="serial", rule=YieldRule(40.0))


# -- backends ---------------------------------------------------------------------------------


def test_process_pool_matches_serial(reference, lot, views, settings, tmp_path):
    summary = run_batch(lot["maps"], views, tmp_path, settings, backend="local", workers=2,
                        rule=YieldRule(40.0))
    assert summary.workers == 2
    workers = {t["worker"] for t in summary.job_timings.values()}
    assert all(not w.endswith(f":{os.getpid()}") for w in workers)
    _assert_same(tmp_path, reference[0])


def test_dask_local_cluster_matches_serial(reference, lot, views, settings, tmp_path):
    pytest.importorskip("distributed")
    environment = dict(os.environ)
    summary = run_batch(lot["maps"], views, tmp_path, settings, backend="dask", dask_local=2,
                        rule=YieldRule(40.0))
    assert dict(os.environ) == environment  # the nannies' pre-spawn settings do not leak here
    assert summary.workers == 2 and summary.timings["ship_s"] > 0
    _assert_same(tmp_path, reference[0])


# -- kill half way, resume --------------------------------------------------------------------


def _cli(*args):
    return [sys.executable, "-c", "from defectfix.cli import main; main()", *map(str, args)]


def test_killed_batch_resumes_to_the_same_result(reference, lot, views, settings, tmp_path):
    out = tmp_path / "out"
    command = _cli("batch", lot["maps"], "--image", lot["view_file"], "--geometry", lot["geometry_file"],
                   "--solver", "sart", "--within-db", 0, "--within-rms", 0, "--iterations", ITERATIONS,
                   "--workers", 1, "--out", out)
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while len(list(out.glob("panels/*/view/done.json"))) < 2:
            assert process.poll() is None, process.stderr.read().decode()
            assert time.monotonic() < deadline, "the batch finished no job within 60 s"
            time.sleep(0.05)
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # the CLI and its pool worker
        process.wait()
        process.stderr.close()
    finished = len(list(out.glob("panels/*/view/done.json")))
    assert finished < GOOD_MAPS, "the batch finished before it was killed"
    assert not (out / "summary.csv").exists()
    # damage one finished job and leave a partial one behind: both are redone
    victim = sorted(out.glob("panels/*/view/corrected.npy"))[0]
    victim.write_bytes(victim.read_bytes()[:100])
    (out / "panels/panel5/.view.tmp-1-dead").mkdir(parents=True)

    resumed = run_batch(lot["maps"], views, out, settings, backend="serial", rule=YieldRule(40.0))
    assert resumed.counts["resumed"] == finished - 1
    assert resumed.counts["removed_partial"] >= 1
    assert resumed.counts["ran"] == GOOD_MAPS + 1 - (finished - 1)
    _assert_same(out, reference[0])


def test_cli_rejects_two_backends(lot, tmp_path):
    result = subprocess.run(_cli("batch", lot["maps"], "--image", lot["view_file"], "--serial",
                                 "--dask-local", 2, "--out", tmp_path), capture_output=True, text=True)
    assert result.returncode == 2
    assert "choose one backend" in result.stderr


def test_eye_box_robust_batch_solves_over_the_pupil_grid(lot, views, tmp_path):
    import json

    sources = [MapSource("panel0", lot["maps"] / "panel0.json")]
    robust = BatchSettings(geometry=lot["geometry"], spec=fixed_sart(ITERATIONS, pupils="grid:2x2"))
    summary = run_batch(sources, views, tmp_path, robust, backend="serial")
    assert summary.counts["ran"] == 1
    metrics = json.loads((tmp_path / "panels/panel0/view/metrics.json").read_text())
    assert metrics["projection"]["pupils"] == 4 and len(metrics["pupils"]) == 4
    with pytest.raises(DefectfixError, match="grid"):
        run_batch(sources, views, tmp_path / "bad", BatchSettings(geometry=lot["geometry"], spec=CorrectionSpec(pupils="grid:2x3")),
                  backend="serial")


def test_batch_settings_take_pupils_in_every_form_and_key_them_by_meaning(lot):
    from defectfix.errors import ProjectionError
    from defectfix.pupils import parse_pupils

    grid = [BatchSettings(geometry=lot["geometry"], spec=CorrectionSpec(pupils=p)) for p in ("grid:2x2", 4, parse_pupils("grid:2x2"))]
    assert len({s.key_text() for s in grid}) == 1 and str(grid[0].spec.pupils) == "grid:2x2"
    points = [BatchSettings(geometry=lot["geometry"], spec=CorrectionSpec(pupils=p)) for p in ("0.5,0;-0.5,0", [(0.5, 0), (-0.5, 0)])]
    assert points[0].key_text() == points[1].key_text() != grid[0].key_text()
    assert BatchSettings(geometry=lot["geometry"]).key_text() != grid[0].key_text()
    with pytest.raises(ProjectionError):
        BatchSettings(geometry=lot["geometry"], spec=CorrectionSpec(pupils=5))


# -- per-job figures --------------------------------------------------------------------------


def test_figures_are_drawn_per_job_only_with_figures_and_for_the_worst_panels(lot, views, settings, tmp_path):
    """Default: retina.png only for the report's worst panels, drawn after the jobs, the same
    figure a job draws with ``figures``; with it every job draws one (and done.json lists it)."""
    import dataclasses

    plain = run_batch(lot["maps"], views, tmp_path / "plain", settings, backend="serial", worst=2)
    drawn = run_batch(lot["maps"], views, tmp_path / "drawn", dataclasses.replace(settings, figures=True),
                      backend="serial", worst=2)
    ok = sorted((r for r in plain.records if r["status"] == "ok"), key=lambda r: r["psnr_corrected_db"])
    worst = {r["panel"] for r in ok[:2]}
    assert plain.timings["report_figures"] == 2 and drawn.timings["report_figures"] == 0
    for record in ok:
        relative = Path("panels") / record["panel"] / "view"
        plain_png, drawn_png = tmp_path / "plain" / relative / "retina.png", tmp_path / "drawn" / relative / "retina.png"
        assert plain_png.exists() == (record["panel"] in worst)
        assert drawn_png.exists()
        assert "retina.png" in json.loads((tmp_path / "drawn" / relative / "done.json").read_text())["files"]
        if record["panel"] in worst:
            assert plain_png.read_bytes() == drawn_png.read_bytes()
        # the figure changes no other output
        for name in ("corrected.npy", "corrected.png"):
            assert (tmp_path / "plain" / relative / name).read_bytes() == (tmp_path / "drawn" / relative / name).read_bytes()
    # resuming the plain batch keeps its jobs (the report's figures are not part of done.json)
    again = run_batch(lot["maps"], views, tmp_path / "plain", settings, backend="serial", worst=2)
    assert again.counts["resumed"] == GOOD_MAPS and again.timings["report_figures"] == 0


@pytest.mark.parametrize("flag", ["--figures", "--no-figures"])
def test_cli_figures_flag_draws_or_omits_every_jobs_figure(lot, tmp_path, flag):
    """With --worst 0 the report draws none itself: retina.png exists exactly when asked for."""
    result = subprocess.run(_cli("batch", lot["maps"], "--image", lot["view_file"], "--geometry", lot["geometry_file"],
                                 "--serial", "--iterations", 2, "--worst", 0, flag, "--out", tmp_path),
                            capture_output=True, text=True)
    assert result.returncode == 1, result.stderr  # the lot's broken map fails its job
    folders = [f for f in (tmp_path / "panels").glob("panel*/view") if (f / "done.json").exists()]
    assert len(folders) == GOOD_MAPS
    assert all((f / "retina.png").exists() == (flag == "--figures") for f in folders)


def test_resume_verifies_older_sha256_records_and_refuses_an_unknown_digest(reference, lot, views, settings, tmp_path):
    """done.json names its files' digest (BLAKE2b); a record without the entry (an older batch)
    holds SHA-256 digests and still resumes, and a record naming an unknown digest, or a digest
    that does not match, is redone."""
    import hashlib
    import shutil

    out = tmp_path / "out"
    shutil.copytree(reference[0], out)
    records = sorted(out.glob("panels/*/view/done.json"))
    assert len(records) == GOOD_MAPS
    for path in records:
        done = json.loads(path.read_text())
        assert done["digest"] == "blake2b"
        for name, digest in done["files"].items():
            assert digest == hashlib.blake2b((path.parent / name).read_bytes()).hexdigest()
    old, unknown, wrong = records[0], records[1], records[2]
    done = json.loads(old.read_text())  # as an older batch wrote it: SHA-256, no "digest"
    del done["digest"]
    done["files"] = {name: hashlib.sha256((old.parent / name).read_bytes()).hexdigest() for name in done["files"]}
    old.write_text(json.dumps(done))
    done = json.loads(unknown.read_text())
    done["digest"] = "crc32"
    unknown.write_text(json.dumps(done))
    done = json.loads(wrong.read_text())
    del done["digest"]  # BLAKE2b digests read as SHA-256: they do not match
    wrong.write_text(json.dumps(done))
    summary = run_batch(lot["maps"], views, out, settings, backend="serial", rule=YieldRule(40.0))
    assert summary.counts["resumed"] == GOOD_MAPS - 2 and summary.counts["ran"] == 3  # 2 redone + the bad map
    _assert_same(out, reference[0])
    assert json.loads(old.read_text()).get("digest") is None  # resumed as it was
