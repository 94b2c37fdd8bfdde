"""The batch report's figures: drawn in the parent from the retinal images the jobs send back,
by the workers where the parent lacks them (resumed jobs), the same bytes either way; the
bounded set of retinal images the parent holds."""

import json
import random
import shutil

import pytest

from defectfix.batch import BatchSettings, load_views, run_batch
from defectfix.batch.report import worst_records
from defectfix.batch.run import _WorstRetinas
from defectfix.defects import DefectMap
from spec_helpers import fixed_sart

PANELS = 5


@pytest.fixture(scope="module")
def lot(tmp_path_factory, small_geometry):
    root = tmp_path_factory.mktemp("figure-lot")
    maps = root / "maps"
    maps.mkdir()
    for i in range(PANELS):
        DefectMap.simulate(small_geometry.display_width_px, small_geometry.display_height_px,
                           density_multiplier=30 * (i + 1), seed=10 + i).write(maps / f"p{i}.json")
    views = load_views(test_images="coffee", geometry=small_geometry)
    return {"root": root, "maps": maps, "views": views,
            "settings": BatchSettings(geometry=small_geometry, spec=fixed_sart(3))}


def _figures(out) -> dict:
    return {path.relative_to(out).as_posix(): path.read_bytes() for path in sorted(out.glob("panels/*/*/retina.png"))}


def test_report_figures_are_the_jobs_own_figures_and_native_resolution(lot, tmp_path):
    """The parent draws the worst panels' figures from the images the jobs sent back: the same
    bytes as the figure a job draws itself (figures=True), each retinal image pixel for pixel."""
    import dataclasses

    from PIL import Image

    report = run_batch(lot["maps"], lot["views"], tmp_path / "report", lot["settings"], backend="serial", worst=2)
    own = run_batch(lot["maps"], lot["views"], tmp_path / "own", dataclasses.replace(lot["settings"], figures=True),
                    backend="serial", worst=2)
    drawn = _figures(tmp_path / "report")
    expected = {f"panels/{r['panel']}/{r['view']}/retina.png" for r in worst_records(report.records, 2)}
    assert set(drawn) == expected and report.timings["report_figures"] == 2
    everything = _figures(tmp_path / "own")
    assert len(everything) == PANELS and own.timings["report_figures"] == 0
    assert all(everything[name] == data for name, data in drawn.items())
    # 16 x 3.2 inches at the dpi that gives each of the four panels (0.245 of the width) the
    # retinal image's own width
    metrics = json.loads((tmp_path / "report" / "panels" / "p0" / "coffee" / "metrics.json").read_text())
    columns = metrics["projection"]["retina_shape"][1]
    with Image.open(tmp_path / "report" / next(iter(drawn))) as image:
        width, height = image.size
    assert width == pytest.approx(columns / 0.245, abs=1) and height == pytest.approx(columns / 0.245 / 5, abs=1)


def test_resumed_worst_panels_are_drawn_by_the_workers_the_same(lot, tmp_path):
    """A worst panel resumed from an earlier run sends no images: a pool worker recomputes and
    draws its figure, byte for byte the figure a fresh run's parent drew."""
    fresh = run_batch(lot["maps"], lot["views"], tmp_path / "fresh", lot["settings"], backend="serial", worst=3)
    worst = worst_records(fresh.records, 3)
    again = tmp_path / "again"
    shutil.copytree(tmp_path / "fresh", again)
    for path in again.glob("panels/*/*/retina.png"):
        path.unlink()
    best = max((r for r in fresh.records if r["status"] == "ok"), key=lambda r: r["psnr_corrected_db"])
    assert best["panel"] not in {r["panel"] for r in worst}
    shutil.rmtree(again / "panels" / best["panel"])  # one job to run, so a pool starts
    summary = run_batch(lot["maps"], lot["views"], again, lot["settings"], backend="local", workers=2, worst=3)
    assert summary.counts["ran"] == 1 and summary.counts["resumed"] == PANELS - 1
    assert summary.timings["report_figures"] == 3
    assert _figures(again) == _figures(tmp_path / "fresh")
    assert (again / "psnr_histogram.png").read_bytes() == (tmp_path / "fresh" / "psnr_histogram.png").read_bytes()


class _Job:
    def __init__(self, panel, view):
        self.panel, self.view = panel, view


@pytest.mark.parametrize("worst", [1, 3, 8])
def test_held_retinas_stay_bounded_and_keep_every_final_worst_panel(worst):
    """Fed records one by one in a random order (several views per panel, ties and infinite
    PSNRs among them), the held images are at most a few times ``worst`` and always include
    the final report's worst panels (:func:`worst_records` of all the records, the oracle)."""
    rng = random.Random(worst)
    records = []
    for panel in range(120):
        for view in ("a", "b"):
            psnr = rng.choice([None, 40.0, rng.uniform(35, 50)])
            records.append({"panel": f"p{panel:03d}", "view": view, "status": rng.choice(["ok"] * 9 + ["error"]),
                            "psnr_corrected_db": psnr})
    rng.shuffle(records)
    held = _WorstRetinas(worst)
    seen, peak = [], 0
    for record in records:
        job = _Job(record["panel"], record["view"])
        held.add(job, object() if record["status"] == "ok" else None, seen)
        seen.append(record)
        peak = max(peak, len(held._held))
    assert peak <= 2 * worst + 8 + 1
    for record in worst_records(records, worst):
        assert held.has(_Job(record["panel"], record["view"]))


def test_no_images_are_held_without_report_figures():
    held = _WorstRetinas(0)
    held.add(_Job("p", "v"), object(), [])
    assert not held.has(_Job("p", "v"))


@pytest.mark.parametrize("worst", [1, 4, 6])
def test_figures_drawn_during_the_lot_are_exactly_the_final_worst_panels(worst):
    """Records arrive in a random order (two views per panel, ties); every figure drawn before
    the end belongs to the final report (the oracle: worst_records of all records), and once
    the last record is in, every one of those has been drawn."""
    rng = random.Random(100 + worst)
    jobs, outcome = [], {}
    for panel in range(12):
        for view in ("a", "b"):
            job = _Job(f"p{panel:02d}", view)
            jobs.append(job)
            outcome[job] = rng.choice([None, 41.0, round(rng.uniform(38, 44), 1)])
    rng.shuffle(jobs)
    held, records, drawn = _WorstRetinas(worst, jobs), [], []
    for job in jobs:
        record = {"panel": job.panel, "view": job.view, "status": "ok", "psnr_corrected_db": outcome[job]}
        held.add(job, ("images of", job.panel, job.view), records)
        records.append(record)
        held.draw_settled(records, lambda j, seen: drawn.append((j.panel, j.view, seen)))
    final = {(r["panel"], r["view"]) for r in worst_records(records, worst)}
    assert len({(p, v) for p, v, _ in drawn}) == len(drawn)  # each once
    assert {(p, v) for p, v, _ in drawn} == final
    assert all(seen == ("images of", p, v) for p, v, seen in drawn)
    assert held.drawn_count == len(final)


def test_a_report_of_very_many_figures_is_drawn_by_the_workers(lot, tmp_path, monkeypatch):
    """Beyond MAX_HELD_FIGURES the jobs send no images (the parent would hold them all): the
    workers recompute and draw the figures, the same bytes."""
    import defectfix.batch.run as run

    fresh = run_batch(lot["maps"], lot["views"], tmp_path / "held", lot["settings"], backend="serial", worst=3)
    monkeypatch.setattr(run, "MAX_HELD_FIGURES", 2)
    drawn = run_batch(lot["maps"], lot["views"], tmp_path / "workers", lot["settings"], backend="serial", worst=3)
    assert drawn.timings["report_figures"] == fresh.timings["report_figures"] == 3
    assert _figures(tmp_path / "workers") == _figures(tmp_path / "held")
