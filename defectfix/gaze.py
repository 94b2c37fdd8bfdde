"""Gaze traces: where the eye's pupil is, frame by frame, and a documented model to simulate them.

Correction for one known pupil (Appendix E) needs to know where the pupil is. A headset's eye
tracker reports it once per frame, late and noisy. This module holds

- :class:`GazeTrace`: pupil centres (mm, relative to the eye-box centre) at increasing times,
  read from / written to CSV (``time_s,x_mm,y_mm``) with clear errors for malformed files and
  for pupils outside the eye box;
- :class:`GazeModel` and :func:`simulate_gaze`: a seeded model of fixations, saccades, drift,
  tracker noise and latency, giving the true trace (what the eye does) and the measured trace
  (what the tracker reports);
- :func:`as_gaze_source`: a trace, a CSV path or a Python callable ``time_s -> (x_mm, y_mm)``
  as one thing the tracked runtime can sample per frame.

The gaze model
--------------
Positions are pupil centres in the eye box (the quantity the projection P depends on); an eye
rotation by theta moves the pupil by about ``rotation_radius_mm * theta`` (the pupil sits about
10 mm in front of the eye's centre of rotation), which is how saccade amplitudes in degrees are
obtained for the main sequence. The eye alternates fixations and saccades:

- **Fixations** last a Gamma-distributed time, shape ``fixation_duration_shape``, mean
  ``fixation_duration_mean_s`` (250 ms: reading and scene viewing, Rayner 1998).
- **Targets** of the next fixation are drawn from a normal distribution about the eye-box centre
  (``fixation_spread_mm`` per axis), rejected until they lie at least
  ``saccade_min_amplitude_mm`` from the current position and ``edge_margin_mm`` inside the
  positions where the whole pupil stays in the eye box.
- **Saccades** follow the main sequence: duration ``saccade_intercept_s + saccade_slope_s_per_deg
  * amplitude_deg`` (21 ms + 2.2 ms per degree, Carpenter 1988), with a minimum-jerk position
  profile ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` (peak speed ``1.875 * amplitude / duration``).
- **Drift** during a fixation is a Brownian motion: after t seconds each axis has moved with
  standard deviation ``drift_std_mm_per_sqrt_s * sqrt(t)``.
- **The tracker** samples once per frame at ``frame_rate_hz``; the sample of frame i reports the
  true position of frame ``i - latency_frames`` (the first frames repeat frame 0) plus
  independent normal noise of standard deviation ``tracker_noise_std_mm`` per axis.

The saccade rate follows: ``1 / (fixation mean + mean saccade duration)``, about 3.5 saccades per
second with the defaults. True positions are clipped to the reachable positions (drift near the
edge), so a simulated true trace always passes :meth:`GazeTrace.check_within_eyebox`; the
measured one may stray past it by the noise and is clipped only by the consumer.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DefectfixError, GazeTraceError, ProjectionError
from .optics import EYEBOX_TOLERANCE_MM, DisplayGeometry, eyebox_reach_mm

__all__ = [
    "GazeTraceError",
    "GazeTrace",
    "GazeModel",
    "GazeEvent",
    "SimulatedGaze",
    "simulate_gaze",
    "eyebox_reach_mm",  # defectfix.optics owns the rule; re-exported for the gaze API
    "check_pupils_in_eyebox",
    "as_gaze_source",
    "CSV_HEADER",
]

CSV_HEADER = ("time_s", "x_mm", "y_mm")


def check_pupils_in_eyebox(points_mm, geometry: DisplayGeometry, *, pupil_diameter_mm: float | None = None,
                           times_s=None) -> None:
    """Raise if any pupil centre lets the pupil leave the eye box.

    Parameters
    ----------
    points_mm : array_like, shape (T, 2)
    geometry : DisplayGeometry
    pupil_diameter_mm : float, optional
        Default ``geometry.pupil_diameter_mm``.
    times_s : array_like, shape (T,), optional
        Named in the message when given.

    Raises
    ------
    ProjectionError
        Naming the first offending sample, its position and the limit.
    """
    points = np.asarray(points_mm, dtype=np.float64).reshape(-1, 2)
    reach = eyebox_reach_mm(geometry, pupil_diameter_mm)
    outside = np.flatnonzero(np.abs(points).max(axis=1) > reach + EYEBOX_TOLERANCE_MM)
    if outside.size:
        i = int(outside[0])
        when = f" at t = {float(np.asarray(times_s)[i]):.4f} s" if times_s is not None else ""
        diameter = geometry.pupil_diameter_mm if pupil_diameter_mm is None else pupil_diameter_mm
        raise ProjectionError(
            f"pupil {i}{when} at ({points[i, 0]:.4f}, {points[i, 1]:.4f}) mm leaves the "
            f"{geometry.eye_box_mm:.2f} mm eye box: a {diameter:g} mm pupil needs |x| and |y| <= "
            f"{reach:.4f} mm ({outside.size} of {len(points)} samples outside)"
        )


@dataclass(frozen=True)
class GazeTrace:
    """Pupil centres at increasing times.

    Attributes
    ----------
    time_s : ndarray, shape (T,), float64
        Strictly increasing sample times.
    pupil_mm : ndarray, shape (T, 2), float64
        Pupil centre (x, y) relative to the eye-box centre, x to the right, y up.
    """

    time_s: np.ndarray
    pupil_mm: np.ndarray

    def __post_init__(self):
        times = np.asarray(self.time_s, dtype=np.float64)
        points = np.asarray(self.pupil_mm, dtype=np.float64)
        if times.ndim != 1 or times.size == 0:
            raise GazeTraceError(f"a gaze trace needs a 1-D array of at least one time, got shape {times.shape}")
        if points.shape != (times.size, 2):
            raise GazeTraceError(f"pupil_mm must have shape ({times.size}, 2), got {points.shape}")
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(points))):
            raise GazeTraceError("a gaze trace holds only finite numbers (no NaN or inf)")
        steps = np.diff(times)
        if np.any(steps <= 0):
            i = int(np.flatnonzero(steps <= 0)[0])
            raise GazeTraceError(
                f"gaze trace times must increase strictly: sample {i + 1} at {times[i + 1]} s "
                f"follows {times[i]} s"
            )
        object.__setattr__(self, "time_s", times)
        object.__setattr__(self, "pupil_mm", points)

    def __len__(self) -> int:
        return self.time_s.size

    @property
    def duration_s(self) -> float:
        """Last time minus first time."""
        return float(self.time_s[-1] - self.time_s[0])

    def at(self, times_s) -> np.ndarray:
        """Pupil centres at ``times_s`` (zero-order hold: the latest sample at or before each time,
        the first sample before the trace starts), shape (len(times_s), 2)."""
        times = np.atleast_1d(np.asarray(times_s, dtype=np.float64))
        index = np.searchsorted(self.time_s, times, side="right") - 1
        return self.pupil_mm[np.clip(index, 0, len(self) - 1)]

    def check_within_eyebox(self, geometry: DisplayGeometry, *, pupil_diameter_mm: float | None = None) -> "GazeTrace":
        """Return self, or raise :class:`~defectfix.errors.ProjectionError` for a pupil outside the eye box."""
        check_pupils_in_eyebox(self.pupil_mm, geometry, pupil_diameter_mm=pupil_diameter_mm, times_s=self.time_s)
        return self

    def to_csv(self, path) -> None:
        """Write ``time_s,x_mm,y_mm`` with a header line (full float precision)."""
        with open(path, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(CSV_HEADER)
            for t, (x, y) in zip(self.time_s, self.pupil_mm):
                writer.writerow((repr(float(t)), repr(float(x)), repr(float(y))))

    @classmethod
    def from_csv(cls, source, *, geometry: DisplayGeometry | None = None,
                 pupil_diameter_mm: float | None = None) -> "GazeTrace":
        """Read a ``time_s,x_mm,y_mm`` CSV (a path, or text with a header line).

        Parameters
        ----------
        source : str or path
            A file path; a string holding a newline is read as the CSV text itself.
        geometry : DisplayGeometry, optional
            When given, every pupil must keep the pupil inside this geometry's eye box.

        Raises
        ------
        GazeTraceError
            Unreadable file, wrong header, a row without exactly three numbers, a non-finite value,
            times that do not increase, or no rows; the message names the line.
        ProjectionError
            A pupil outside the eye box (only with ``geometry``).
        """
        if isinstance(source, str) and "\n" in source:
            text, name = source, "<text>"
        else:
            try:
                text, name = Path(source).read_text(), str(source)
            except (OSError, UnicodeDecodeError) as exc:
                raise GazeTraceError(f"cannot read gaze trace {source}: {exc}") from None
        rows = [row for row in csv.reader(io.StringIO(text))]
        lines = [(n + 1, row) for n, row in enumerate(rows) if any(cell.strip() for cell in row)]
        if not lines:
            raise GazeTraceError(f"{name}: empty gaze trace (expected a header {','.join(CSV_HEADER)})")
        header_line, header = lines[0]
        if tuple(cell.strip().lower() for cell in header) != CSV_HEADER:
            raise GazeTraceError(
                f"{name} line {header_line}: header must be {','.join(CSV_HEADER)}, got {','.join(header)!r}"
            )
        values = []
        for number, row in lines[1:]:
            if len(row) != 3:
                raise GazeTraceError(f"{name} line {number}: expected 3 values (time_s,x_mm,y_mm), got {len(row)}")
            try:
                triple = tuple(float(cell) for cell in row)
            except ValueError:
                raise GazeTraceError(f"{name} line {number}: not a number in {','.join(row)!r}") from None
            if not all(math.isfinite(v) for v in triple):
                raise GazeTraceError(f"{name} line {number}: values must be finite, got {','.join(row)!r}")
            values.append(triple)
        if not values:
            raise GazeTraceError(f"{name}: the gaze trace has a header but no samples")
        data = np.asarray(values)
        try:
            trace = cls(data[:, 0], data[:, 1:])
        except GazeTraceError as exc:
            raise GazeTraceError(f"{name}: {exc}") from None
        if geometry is not None:
            trace.check_within_eyebox(geometry, pupil_diameter_mm=pupil_diameter_mm)
        return trace


@dataclass(frozen=True)
class GazeModel:
    """Parameters of the simulated eye and tracker (see the module docstring for the model).

    Attributes
    ----------
    frame_rate_hz : float
        Display and tracker rate (one sample per frame).
    fixation_duration_mean_s, fixation_duration_shape : float
        Gamma distribution of fixation durations (std = mean / sqrt(shape)).
    fixation_spread_mm : float
        Per-axis standard deviation of fixation targets about the eye-box centre.
    saccade_min_amplitude_mm : float
        Smallest distance between consecutive fixation targets.
    saccade_intercept_s, saccade_slope_s_per_deg : float
        Main sequence: duration = intercept + slope * amplitude in degrees.
    rotation_radius_mm : float
        Distance from the eye's centre of rotation to the pupil (converts mm to degrees).
    drift_std_mm_per_sqrt_s : float
        Brownian drift during fixations.
    tracker_noise_std_mm : float
        Per-axis standard deviation of the tracker's measurement noise.
    latency_frames : int
        Frames between the eye being somewhere and the tracker reporting it.
    edge_margin_mm : float
        Fixation targets stay this far inside the reachable positions.
    """

    frame_rate_hz: float = 90.0
    fixation_duration_mean_s: float = 0.25
    fixation_duration_shape: float = 4.0
    fixation_spread_mm: float = 0.7
    saccade_min_amplitude_mm: float = 0.15
    saccade_intercept_s: float = 0.021
    saccade_slope_s_per_deg: float = 0.0022
    rotation_radius_mm: float = 10.0
    drift_std_mm_per_sqrt_s: float = 0.03
    tracker_noise_std_mm: float = 0.02
    latency_frames: int = 2
    edge_margin_mm: float = 0.1

    def __post_init__(self):
        positive = ("frame_rate_hz", "fixation_duration_mean_s", "fixation_duration_shape", "fixation_spread_mm",
                    "saccade_slope_s_per_deg", "rotation_radius_mm")
        nonnegative = ("saccade_min_amplitude_mm", "saccade_intercept_s", "drift_std_mm_per_sqrt_s",
                       "tracker_noise_std_mm", "edge_margin_mm")
        for name in positive + nonnegative:
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0 or (
                    name in positive and value == 0):
                kind = "positive" if name in positive else "nonnegative"
                raise DefectfixError(f"GazeModel.{name} must be a finite {kind} number, got {value!r}")
        if not isinstance(self.latency_frames, (int, np.integer)) or self.latency_frames < 0:
            raise DefectfixError(f"GazeModel.latency_frames must be an integer >= 0, got {self.latency_frames!r}")

    def saccade_duration_s(self, amplitude_mm) -> np.ndarray:
        """Main-sequence duration of a saccade moving the pupil by ``amplitude_mm``."""
        degrees = np.degrees(np.asarray(amplitude_mm, dtype=np.float64) / self.rotation_radius_mm)
        return self.saccade_intercept_s + self.saccade_slope_s_per_deg * degrees


@dataclass(frozen=True)
class GazeEvent:
    """One fixation or saccade of a simulated trace (continuous time).

    Attributes
    ----------
    kind : {'fixation', 'saccade'}
    start_s, end_s : float
    start_mm, end_mm : (float, float)
        Position at the start and end (a fixation's anchor for both; its drift is not included).
    """

    kind: str
    start_s: float
    end_s: float
    start_mm: tuple
    end_mm: tuple

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s

    @property
    def amplitude_mm(self) -> float:
        return float(math.hypot(self.end_mm[0] - self.start_mm[0], self.end_mm[1] - self.start_mm[1]))


@dataclass(frozen=True)
class SimulatedGaze:
    """What :func:`simulate_gaze` returns.

    Attributes
    ----------
    true : GazeTrace
        Where the pupil is at each frame.
    measured : GazeTrace
        What the tracker reports at each frame (same times; delayed and noisy).
    in_saccade : ndarray, shape (T,), bool
        Ground truth: the frame falls inside a saccade.
    events : tuple of GazeEvent
    model : GazeModel
    """

    true: GazeTrace
    measured: GazeTrace
    in_saccade: np.ndarray
    events: tuple
    model: GazeModel = field(repr=False)

    def fixations(self) -> list:
        return [e for e in self.events if e.kind == "fixation"]

    def saccades(self) -> list:
        return [e for e in self.events if e.kind == "saccade"]


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


def _draw_target(rng, model: GazeModel, current, limit: float):
    for _ in range(10_000):
        target = rng.normal(0.0, model.fixation_spread_mm, size=2)
        if np.abs(target).max() <= limit and (current is None or math.dist(target, current)
                                             >= model.saccade_min_amplitude_mm):
            return target
    raise DefectfixError(  # pragma: no cover - only for a degenerate model
        f"cannot draw a fixation target within {limit:.3f} mm at least "
        f"{model.saccade_min_amplitude_mm} mm from {current}: the model does not fit the eye box"
    )


def simulate_gaze(geometry: DisplayGeometry, duration_s: float, *, model: GazeModel | None = None,
                  seed: int = 0, pupil_diameter_mm: float | None = None) -> SimulatedGaze:
    """Simulate a true and a measured gaze trace (see the module docstring for the model).

    Parameters
    ----------
    geometry : DisplayGeometry
        Its eye box bounds the positions.
    duration_s : float
        Length of the trace; frames at ``k / model.frame_rate_hz`` for ``k = 0 .. floor(duration * rate)``.
    model : GazeModel, optional
    seed : int
        The same seed gives the same traces.
    pupil_diameter_mm : float, optional
        Default ``geometry.pupil_diameter_mm``.

    Returns
    -------
    SimulatedGaze

    Raises
    ------
    DefectfixError
        A non-positive duration, or an eye box with no room for the pupil to move.
    """
    model = model or GazeModel()
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0):
        raise DefectfixError(f"duration_s must be a positive number of seconds, got {duration_s!r}")
    reach = eyebox_reach_mm(geometry, pupil_diameter_mm)
    limit = reach - model.edge_margin_mm
    if limit <= model.saccade_min_amplitude_mm:
        raise DefectfixError(
            f"the eye box leaves the pupil {reach:.3f} mm of travel: too little for the gaze model "
            f"(edge margin {model.edge_margin_mm} mm, minimum saccade {model.saccade_min_amplitude_mm} mm)"
        )
    rng = np.random.default_rng(seed)
    rate = float(model.frame_rate_hz)
    times = np.arange(int(math.floor(duration_s * rate)) + 1) / rate
    positions = np.empty((times.size, 2))
    in_saccade = np.zeros(times.size, dtype=bool)
    events = []
    t, anchor = 0.0, _draw_target(rng, model, None, limit)
    frame = 0
    step_std = model.drift_std_mm_per_sqrt_s * math.sqrt(1.0 / rate)
    while frame < times.size:
        # Fixation: Brownian drift about the anchor, sampled at the frames inside it.
        duration = float(rng.gamma(model.fixation_duration_shape,
                                   model.fixation_duration_mean_s / model.fixation_duration_shape))
        end = t + duration
        events.append(GazeEvent("fixation", t, end, tuple(anchor), tuple(anchor)))
        inside = frame + int(np.searchsorted(times[frame:], end, side="left"))
        count = inside - frame
        drift = np.cumsum(rng.normal(0.0, step_std, size=(count, 2)), axis=0) if count else np.zeros((0, 2))
        positions[frame:inside] = np.clip(anchor + drift, -reach, reach)
        leave = positions[inside - 1] if count else anchor
        frame, t = inside, end
        if frame >= times.size:
            break
        # Saccade: minimum-jerk from where drift left the eye to the next target.
        target = _draw_target(rng, model, leave, limit)
        duration = float(model.saccade_duration_s(math.dist(leave, target)))
        end = t + duration
        events.append(GazeEvent("saccade", t, end, tuple(leave), tuple(target)))
        inside = frame + int(np.searchsorted(times[frame:], end, side="left"))
        tau = (times[frame:inside] - t) / duration
        positions[frame:inside] = leave + _min_jerk(tau)[:, None] * (target - leave)
        in_saccade[frame:inside] = True
        frame, t, anchor = inside, end, target
    lag = model.latency_frames
    delayed = positions[np.maximum(np.arange(times.size) - lag, 0)]
    measured = delayed + rng.normal(0.0, model.tracker_noise_std_mm, size=positions.shape)
    return SimulatedGaze(GazeTrace(times, positions), GazeTrace(times, measured), in_saccade,
                         tuple(events), model)


def as_gaze_source(source, *, geometry: DisplayGeometry | None = None):
    """One callable ``times_s -> pupils (T, 2)`` from a trace, a CSV path or a callable.

    Parameters
    ----------
    source : GazeTrace, str, path or callable
        A callable takes one time in seconds and returns ``(x_mm, y_mm)``.
    geometry : DisplayGeometry, optional
        When given, every pupil returned is checked against its eye box.

    Raises
    ------
    GazeTraceError
        A source of another type, an unreadable CSV, or a callable returning something other than
        two finite numbers.
    ProjectionError
        A pupil outside the eye box (with ``geometry``).
    """
    if isinstance(source, (str, Path)):
        source = GazeTrace.from_csv(source, geometry=geometry)
    if isinstance(source, GazeTrace):
        trace = source if geometry is None else source.check_within_eyebox(geometry)
        return trace.at
    if not callable(source):
        raise GazeTraceError(f"a gaze source is a GazeTrace, a CSV path or a callable, got {type(source).__name__}")

    def sample(times_s):
        times = np.atleast_1d(np.asarray(times_s, dtype=np.float64))
        out = np.empty((times.size, 2))
        for i, t in enumerate(times):
            try:
                value = np.asarray(source(float(t)), dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise GazeTraceError(f"the gaze callable failed at t = {t} s: {exc}") from None
            if value.shape != (2,) or not np.all(np.isfinite(value)):
                raise GazeTraceError(f"the gaze callable must return two finite numbers (x_mm, y_mm), "
                                     f"got {value!r} at t = {t} s")
            out[i] = value
        if geometry is not None:
            check_pupils_in_eyebox(out, geometry, times_s=times)
        return out

    return sample
