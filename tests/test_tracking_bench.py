"""``defectfix bench gaze`` end to end on a short trace and a coarse retina (the tables it writes
and the latencies they quote are the ones the run measured)."""

import csv

import numpy as np
import pytest


def test_the_gaze_benchmark_writes_its_tables(tmp_path):
    from defectfix.bench.gaze import run_gaze

    result = run_gaze(tmp_path, duration_s=1.0, retina_oversample=0.5, iterations=2, fixation_iterations=2,
                      robust_pupils=4, bank_pupils=4, latencies_ms=(0.0,), offsets_mm=(0.0,),
                      progressive=((1, None), (2, 1)))
    info, rows = result["info"], result["rows"]
    methods = [r["method"] for r in rows]
    assert "re-solve per fixation (measured here)" in methods
    assert "per-frame iterations (2/frame, first after 1 frames)" in methods
    # the measured rows carry this run's medians
    solves = [t.total_s for t in info["timings"]]
    measured = next(r for r in rows if r["method"] == "re-solve per fixation (measured here)")
    assert measured["latency_ms"] == pytest.approx(1e3 * np.median(solves))
    starts = [t.build_s + t.setup_s for t in info["both_timings"]]
    frames = max(1, int(np.ceil(np.median(starts) * info["frame_rate_hz"])))
    assert f"per-frame iterations (1/frame, measured here: first after {frames} frames)" in methods
    row = next(r for r in rows if r["method"].startswith("per-frame iterations (1/frame, measured"))
    assert row["measured_setup_ms"] == pytest.approx(1e3 * np.median(starts))
    for p in info["progressive"].values():
        assert p["step_ms"] > 0 and p["first_ms"] > 0
    assert info["blend_count"] >= 1 and info["blend_ms"] > 0
    text = (tmp_path / "gaze.md").read_text()
    assert "for the first frame of a fixation" in text and "median of" in text
    with open(tmp_path / "gaze.csv") as fh:
        assert [r["method"] for r in csv.DictReader(fh)] == methods
    assert (tmp_path / "gaze.png").stat().st_size > 0
