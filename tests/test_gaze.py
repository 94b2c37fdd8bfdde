"""Gaze traces and the simulated gaze model (defectfix.gaze).

The statistics tests check the simulator against the parameters the module documents, with
tolerances from sampling theory (a few standard errors), not against numbers the code produced.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from defectfix.errors import DefectfixError, ProjectionError
from defectfix.gaze import (
    GazeModel,
    GazeTrace,
    GazeTraceError,
    as_gaze_source,
    check_pupils_in_eyebox,
    eyebox_reach_mm,
    simulate_gaze,
)
from defectfix.optics import DisplayGeometry

GEOMETRY = DisplayGeometry.prototype()
REACH = 0.5 * (GEOMETRY.eye_box_mm - GEOMETRY.pupil_diameter_mm)  # the rule of build_projection


@pytest.fixture(scope="module")
def long_gaze():
    return simulate_gaze(GEOMETRY, 120.0, seed=11)


def test_reach_is_the_projection_rule():
    import defectfix.optics
    from defectfix.projection import eyebox_pupil_grid

    assert eyebox_reach_mm is defectfix.optics.eyebox_reach_mm  # one owner of the rule
    assert eyebox_reach_mm(GEOMETRY) == pytest.approx(REACH)
    assert eyebox_reach_mm(GEOMETRY, 1.0) == pytest.approx(0.5 * (GEOMETRY.eye_box_mm - 1.0))
    # the eye-box grid's corners lie on the reach, inside the rule
    corners = eyebox_pupil_grid(GEOMETRY, 9)
    assert np.abs(corners).max() == pytest.approx(REACH)
    check_pupils_in_eyebox(corners, GEOMETRY)
    # build_projection accepts a pupil exactly at the reach and refuses one just beyond it
    from defectfix.projection import _sampling_for

    _sampling_for(GEOMETRY, (4, 4), (REACH, -REACH), None, None, 4, 1.0)
    with pytest.raises(ProjectionError):
        _sampling_for(GEOMETRY, (4, 4), (REACH + 1e-3, 0.0), None, None, 4, 1.0)


def test_csv_round_trip(tmp_path):
    trace = GazeTrace(np.array([0.0, 0.011, 0.0222]), np.array([[0.0, 0.1], [-0.3, 0.25], [1.5, -1.9]]))
    path = tmp_path / "gaze.csv"
    trace.to_csv(path)
    assert path.read_text().splitlines()[0] == "time_s,x_mm,y_mm"
    back = GazeTrace.from_csv(path, geometry=GEOMETRY)
    np.testing.assert_array_equal(back.time_s, trace.time_s)
    np.testing.assert_array_equal(back.pupil_mm, trace.pupil_mm)


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty"),
        ("t,x,y\n0,0,0\n", "header must be time_s,x_mm,y_mm"),
        ("time_s,x_mm,y_mm\n", "no samples"),
        ("time_s,x_mm,y_mm\n0,0\n", "line 2: expected 3 values"),
        ("time_s,x_mm,y_mm\n0,0,0\n0.1,a,0\n", "line 3: not a number"),
        ("time_s,x_mm,y_mm\n0,nan,0\n", "line 2: values must be finite"),
        ("time_s,x_mm,y_mm\n0,0,0\n0.2,0,0\n0.1,0,0\n", "increase strictly"),
        ("time_s,x_mm,y_mm\n0,0,0\n0,0,0\n", "increase strictly"),
    ],
)
def test_malformed_csv_is_a_clear_error(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(GazeTraceError, match=message):
        GazeTrace.from_csv(path)
    assert issubclass(GazeTraceError, DefectfixError)  # the CLI's exit code 2


def test_unreadable_file_is_a_clear_error(tmp_path):
    with pytest.raises(GazeTraceError, match="cannot read gaze trace"):
        GazeTrace.from_csv(tmp_path / "missing.csv")


@pytest.mark.parametrize("point", [(REACH + 0.01, 0.0), (0.0, -REACH - 0.01), (5.0, 5.0)])
def test_pupil_outside_the_eye_box_is_refused(point):
    text = f"time_s,x_mm,y_mm\n0,0,0\n0.5,{point[0]},{point[1]}\n"
    with pytest.raises(ProjectionError, match=r"pupil 1 at t = 0.5000 s .* leaves the 7.93 mm eye box"):
        GazeTrace.from_csv(text, geometry=GEOMETRY)
    GazeTrace.from_csv(text)  # without a geometry nothing is checked
    # a smaller pupil has more room
    check_pupils_in_eyebox([[REACH + 0.4, 0.0]], GEOMETRY, pupil_diameter_mm=3.0)


def test_callable_source_is_checked():
    inside = as_gaze_source(lambda t: (0.1 * t, 0.0), geometry=GEOMETRY)
    np.testing.assert_allclose(inside([0.0, 1.0]), [[0.0, 0.0], [0.1, 0.0]])
    with pytest.raises(ProjectionError):
        as_gaze_source(lambda t: (3.0, 0.0), geometry=GEOMETRY)([0.0])
    with pytest.raises(GazeTraceError, match="two finite numbers"):
        as_gaze_source(lambda t: (1.0,))([0.0])
    with pytest.raises(GazeTraceError, match="a GazeTrace, a CSV path or a callable"):
        as_gaze_source(42)


def test_zero_order_hold():
    trace = GazeTrace(np.array([0.0, 1.0]), np.array([[0.0, 0.0], [1.0, 1.0]]))
    np.testing.assert_array_equal(trace.at([-1.0, 0.0, 0.99, 1.0, 5.0]),
                                  [[0, 0], [0, 0], [0, 0], [1, 1], [1, 1]])


def test_model_rejects_bad_parameters():
    with pytest.raises(DefectfixError, match="latency_frames"):
        GazeModel(latency_frames=-1)
    with pytest.raises(DefectfixError, match="fixation_duration_mean_s"):
        GazeModel(fixation_duration_mean_s=0.0)
    with pytest.raises(DefectfixError, match="duration_s"):
        simulate_gaze(GEOMETRY, -1.0)


def test_same_seed_same_trace():
    a, b = simulate_gaze(GEOMETRY, 2.0, seed=3), simulate_gaze(GEOMETRY, 2.0, seed=3)
    np.testing.assert_array_equal(a.measured.pupil_mm, b.measured.pupil_mm)
    assert not np.array_equal(a.measured.pupil_mm, simulate_gaze(GEOMETRY, 2.0, seed=4).measured.pupil_mm)


def test_true_trace_stays_in_the_eye_box(long_gaze):
    long_gaze.true.check_within_eyebox(GEOMETRY)
    model = long_gaze.model
    assert len(long_gaze.true) == int(120.0 * model.frame_rate_hz) + 1
    np.testing.assert_allclose(np.diff(long_gaze.true.time_s), 1 / model.frame_rate_hz)


def test_fixation_durations_match_the_gamma_parameters(long_gaze):
    model = long_gaze.model
    durations = np.array([e.duration_s for e in long_gaze.fixations()[:-1]])  # the last is cut off
    n = durations.size
    std = model.fixation_duration_mean_s / math.sqrt(model.fixation_duration_shape)
    assert abs(durations.mean() - model.fixation_duration_mean_s) < 4 * std / math.sqrt(n)
    assert durations.std() == pytest.approx(std, rel=0.15)


def test_saccades_follow_the_main_sequence(long_gaze):
    model = long_gaze.model
    for event in long_gaze.saccades():
        degrees = math.degrees(event.amplitude_mm / model.rotation_radius_mm)
        assert event.duration_s == pytest.approx(model.saccade_intercept_s + model.saccade_slope_s_per_deg * degrees)
        assert event.amplitude_mm >= model.saccade_min_amplitude_mm
    # peak speed of a minimum-jerk profile: 1.875 amplitude / duration (analytic); frames sample
    # the profile, so the fastest frame-to-frame step is slightly below it
    event = max(long_gaze.saccades(), key=lambda e: e.duration_s)
    times, pupils = long_gaze.true.time_s, long_gaze.true.pupil_mm
    inside = (times >= event.start_s - 0.02) & (times <= event.end_s + 0.02)
    speed = np.hypot(*np.diff(pupils[inside], axis=0).T) * model.frame_rate_hz
    peak = 1.875 * event.amplitude_mm / event.duration_s
    assert 0.8 * peak < speed.max() <= 1.02 * peak


def test_saccade_rate(long_gaze):
    model = long_gaze.model
    saccades = long_gaze.saccades()
    expected_rate = 1.0 / (model.fixation_duration_mean_s + np.mean([e.duration_s for e in saccades]))
    # a renewal process: the count over T has relative standard error about cv / sqrt(n)
    assert len(saccades) / 120.0 == pytest.approx(expected_rate, rel=0.08)
    # with the defaults the documented rate is about 3.5 per second
    assert 3.0 < len(saccades) / 120.0 < 4.0


def test_tracker_noise_and_latency(long_gaze):
    model = long_gaze.model
    true, measured = long_gaze.true.pupil_mm, long_gaze.measured.pupil_mm
    errors = {lag: np.mean(np.sum((measured[10:] - true[10 - lag:len(true) - lag]) ** 2, axis=1))
              for lag in range(0, 6)}
    assert min(errors, key=errors.get) == model.latency_frames
    residual = measured[model.latency_frames:] - true[:len(true) - model.latency_frames]
    n = residual.size
    assert residual.std() == pytest.approx(model.tracker_noise_std_mm, rel=4 / math.sqrt(2 * n))
    assert abs(residual.mean()) < 4 * model.tracker_noise_std_mm / math.sqrt(n)


def test_drift_is_brownian():
    model = GazeModel(drift_std_mm_per_sqrt_s=0.05, fixation_duration_mean_s=2.0, fixation_duration_shape=50.0)
    gaze = simulate_gaze(GEOMETRY, 200.0, model=model, seed=5)
    times, pupils = gaze.true.time_s, gaze.true.pupil_mm
    steps = []
    for event in gaze.fixations()[:-1]:
        inside = np.flatnonzero((times >= event.start_s) & (times < event.end_s))
        steps.append(np.diff(pupils[inside], axis=0))
    steps = np.concatenate(steps)
    expected = model.drift_std_mm_per_sqrt_s * math.sqrt(1 / model.frame_rate_hz)
    assert steps.std() == pytest.approx(expected, rel=0.05)


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.5, 4.0))
def test_the_gaze_check_and_the_projection_agree_on_every_pupil(x, y, diameter):
    # one rule for both: a pupil the trace check accepts is one P can be built for, and back
    from defectfix.projection import _sampling_for

    try:
        check_pupils_in_eyebox([(x, y)], GEOMETRY, pupil_diameter_mm=diameter)
        accepted_by_gaze = True
    except ProjectionError:
        accepted_by_gaze = False
    try:
        _sampling_for(GEOMETRY, (4, 4), (x, y), diameter, None, 4, 1.0)
        accepted_by_projection = True
    except ProjectionError:
        accepted_by_projection = False
    assert accepted_by_gaze == accepted_by_projection
    # and the explicit rule: max(|x|, |y|) + d/2 <= eye_box/2 (away from the edge's rounding)
    margin = 0.5 * GEOMETRY.eye_box_mm - (max(abs(x), abs(y)) + 0.5 * diameter)
    if abs(margin) > 1e-6:
        assert accepted_by_gaze == (margin > 0)
