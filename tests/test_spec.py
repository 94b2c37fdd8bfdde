"""CorrectionSpec and StoppingRule: one place for every default, checked settings, round trips."""

import json

import pytest

from defectfix.errors import DefectfixError
from defectfix.spec import CorrectionSpec, StoppingRule, default
from solvers.certificate import db_tolerance

from conftest import run_cli


def test_defaults_are_the_certified_pg_correction():
    spec = CorrectionSpec()
    assert (spec.solver, spec.target, str(spec.pupils), spec.headroom, spec.localize_radius_ei) == \
        ("pg", "panel", "center", 0.0, None)
    assert spec.stop == StoppingRule(within_db=0.1, within_rms=0.1, max_iterations=500, stall=0.7)
    assert default("max_iterations") == 500 and default("solver") == "pg"


def test_stop_options_follow_from_the_goals():
    entries = 80_712.0
    options = StoppingRule().solver_options(entries)
    assert options["gap_rtol"] == pytest.approx(1 - 10 ** (-0.01))
    assert options["gap_atol"] == pytest.approx(0.5 * (0.1 / 255) ** 2 * entries)
    assert options["max_iter"] == 500 and options["tol"] == 0.0 and options["gap_stall"] == 0.7
    # a relative gap of db_tolerance(d) is exactly d dB between f and f - gap
    f = 3.0
    assert 10 * __import__("math").log10(f / (f - db_tolerance(0.1) * f)) == pytest.approx(0.1)


def test_no_goal_is_a_fixed_count_whatever_the_stall():
    assert StoppingRule(within_db=0, within_rms=0, max_iterations=7) == StoppingRule.fixed(7)
    assert not StoppingRule.fixed(7).certified
    assert StoppingRule.fixed(7).solver_options(10.0) == {"max_iter": 7, "tol": 0.0, "record_change": False}


def test_round_trip_and_records_from_before_the_spec():
    spec = CorrectionSpec(solver="sart", stop=StoppingRule(within_db=0.05, max_iterations=900), pupils="grid:3x3",
                          headroom=0.05, localize_radius_ei=1.5, solver_options={"relaxation": 1.2})
    data = json.loads(json.dumps(spec.to_dict()))
    assert CorrectionSpec.from_dict(data) == spec
    assert CorrectionSpec.from_dict(data).key_text() == spec.key_text()
    old = CorrectionSpec.from_dict({"solver": "sart", "iterations": 30, "target": "ideal"})
    assert old.stop == StoppingRule.fixed(30) and old.target == "ideal"
    with pytest.raises(DefectfixError, match="unknown correction setting"):
        CorrectionSpec.from_dict({"solvr": "pg"})


@pytest.mark.parametrize("fields, message", [
    ({"solver": "magic"}, "unknown solver"),
    ({"target": "retina"}, "target must be one of"),
    ({"headroom": 5}, "5 % is 0.05"),
    ({"localize_radius_ei": -1}, "localize radius"),
    ({"solver_options": [1]}, "mapping of option names"),
    ({"stop": 3}, "StoppingRule"),
])
def test_bad_specs_are_one_specific_error(fields, message):
    with pytest.raises(DefectfixError, match=message):
        CorrectionSpec(**fields)


@pytest.mark.parametrize("fields, message", [
    ({"within_db": -1}, "dB"), ({"within_rms": float("nan")}, "8-bit"), ({"max_iterations": 0}, "cap"),
    ({"stall": 1.5}, "stall"), ({"max_iterations": 2.5}, "cap"),
])
def test_bad_stopping_rules_are_one_specific_error(fields, message):
    with pytest.raises(DefectfixError, match=message):
        StoppingRule(**fields)


@pytest.mark.parametrize("option, value", [("--within-db", "-1"), ("--within-rms", "nan")])
def test_cli_refuses_a_bad_goal_in_one_line(tmp_path, option, value):
    proc = run_cli("demo", option, value, "--out", tmp_path / "o", check=False)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "o").exists()
