"""Usage errors of every command, through the real entry point: one line on stderr, exit code 2.

Usage errors (a value of the wrong type or out of range, an unknown choice, option or command, a
missing option or argument) are raised by click's parser, which typer bundles a copy of since
0.2x; older typer raises ``click``'s own classes. The entry point must turn either into one line,
so the same cases also run against the newest and the oldest typer and rich that pyproject
allows, installed into a temporary folder in front of the tested set.
"""

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# (arguments, what the one line must say): at least one per command, each failing in the parser
USAGE_ERRORS = [
    (["demo", "--density-multiplier", "abc"], "--density-multiplier"),
    (["demo", "--iterations", "0"], "--iterations"),
    (["geometry", "extra"], "extra"),
    (["correct", "--iterations", "0", "--image", "v.png", "--defects", "m.json", "--out", "o"], "--iterations"),
    (["correct", "--iterations", "abc", "--image", "v.png", "--defects", "m.json", "--out", "o"], "--iterations"),
    (["correct", "--headroom", "abc", "--image", "v.png", "--defects", "m.json", "--out", "o"], "--headroom"),
    (["correct", "--defects", "m.json", "--out", "o"], "--image"),
    (["batch", "lot", "--workers", "0", "--out", "o"], "--workers"),
    (["batch", "--out", "o"], "MAPS"),
    (["compile", "--defects", "m.json", "--hops", "abc", "--out", "p.npz"], "--hops"),
    (["export-onnx", "--defects", "m.json", "--weights", "foo", "--out", "s.onnx"], "--weights"),
    (["bundle", "--out", "b"], "--defects"),
    (["runtime", "b", "--frames", "f", "--antialias", "foo"], "--antialias"),
    (["runtime", "b"], "--frames"),
    (["serve", "--port", "abc"], "--port"),
    (["defects", "simulate", "--class", "V", "--out", "x.json"], "--class"),
    (["defects", "simulate", "--out", "x.json", "--clusters", "-1"], "--clusters"),
    (["defects", "classify"], "MAP_FILE"),
    (["bench", "batch", "--rounds", "abc"], "--rounds"),
    (["nosuch"], "nosuch"),
]

# a few kinds of parser error, for the runs against the newest and oldest typer
RANGE_CASES = [USAGE_ERRORS[i] for i in (0, 3, 6, 10, 15, 17, 19)] + [(["correct", "--bogus"], "--bogus")]


def _leaf_commands():
    import typer.main

    from defectfix.cli import app

    def walk(command, path):
        children = getattr(command, "commands", None)
        if not children:
            yield tuple(path)
            return
        for name, child in children.items():
            yield from walk(child, [*path, name])

    return sorted(walk(typer.main.get_command(app), []))


def _assert_one_line(proc, message):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    # the case of a missing argument's name ('MAPS', 'maps') differs between typer versions
    assert lines[0].startswith("defectfix: error: ") and message.lower() in lines[0].lower(), lines[0]
    assert "Traceback" not in proc.stderr and proc.stdout == "", proc.stdout


def _console_script():
    script = shutil.which("defectfix")
    assert script, "the defectfix console script is not on PATH (pip install -e .)"
    return script


def _command_of(args):
    return tuple(args[:2]) if args[0] in ("defects", "bench") else (args[0],)


def _uncovered_commands():
    """Leaf commands no case of USAGE_ERRORS runs (the benchmarks: they get an unknown option)."""
    covered = {_command_of(args) for args, _ in USAGE_ERRORS}
    return [leaf for leaf in _leaf_commands() if leaf not in covered]


def test_every_command_has_a_usage_error_case():
    missing = [leaf for leaf in _uncovered_commands() if leaf[0] != "bench"]
    assert not missing, f"commands without a usage error case: {missing}"


@pytest.mark.parametrize("args, message", USAGE_ERRORS, ids=[" ".join(a) for a, _ in USAGE_ERRORS])
def test_usage_error_is_one_line_and_exit_code_2(tmp_path, args, message):
    proc = subprocess.run([_console_script(), *args], capture_output=True, text=True, cwd=tmp_path, timeout=120,
                          env={**os.environ, "COLUMNS": "200"})
    _assert_one_line(proc, message)
    assert not any(tmp_path.iterdir()), "a usage error wrote files"


@pytest.mark.parametrize("command", _uncovered_commands(), ids=" ".join)
def test_unknown_option_of_every_other_command_is_one_line(tmp_path, command):
    proc = subprocess.run([sys.executable, "-m", "defectfix", *command, "--no-such-option"], capture_output=True,
                          text=True, cwd=tmp_path, timeout=120)
    _assert_one_line(proc, "--no-such-option")


@pytest.mark.parametrize("args", [[], ["defects"], ["bench"]])
def test_a_group_without_a_command_shows_its_help_and_exits_0(args):
    proc = subprocess.run([_console_script(), *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "COLUMNS": "200"})
    assert proc.returncode == 0, proc.stderr
    assert "Usage:" in proc.stdout and proc.stderr == ""


def _requirement(name, which):
    """``name``'s requirement for the newest ('typer>=0.15.4', as pyproject gives it) or the oldest
    ('typer==0.15.4', its lower bound) version pyproject allows."""
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    spec = next(d for d in dependencies if re.split(r"[<>=!~\[ ;]", d, maxsplit=1)[0] == name)
    if which == "newest":
        return spec
    lower = re.search(r">=\s*([\w.]+)", spec)
    assert lower, f"pyproject gives {name} no lower bound: {spec}"
    return f"{name}=={lower[1]}"


@pytest.fixture(scope="module", params=["newest", "oldest"])
def cli_packages(request, tmp_path_factory):
    """A folder with the newest (or oldest) typer and rich pyproject allows, and what pip adds for
    them (click for older typer)."""
    target = tmp_path_factory.mktemp(request.param)
    requirements = [_requirement("typer", request.param), _requirement("rich", request.param)]
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                           "--no-input", "--target", str(target), *requirements],
                          capture_output=True, text=True, timeout=180)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["pip failed"])[-1]
        pytest.skip(f"cannot install {' '.join(requirements)} from the package index: {last}")
    return target


def test_usage_errors_with_the_newest_and_oldest_typer_pyproject_allows(cli_packages, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(cli_packages), str(ROOT)]), "COLUMNS": "200"}
    installed = next(cli_packages.glob("typer-*.dist-info")).name.removesuffix(".dist-info").split("-")[1]
    check = "import typer, defectfix.cli.app; print(typer.__version__, typer.__file__)"
    version, where = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True,
                                    env=env, check=True, timeout=120).stdout.split()
    assert version == installed and where.startswith(str(cli_packages)), (version, where)
    for args, message in RANGE_CASES:
        proc = subprocess.run([sys.executable, "-m", "defectfix", *args], capture_output=True, text=True,
                              cwd=tmp_path, env=env, timeout=120)
        _assert_one_line(proc, message)
    proc = subprocess.run([sys.executable, "-m", "defectfix", "defects"], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0 and "Usage:" in proc.stdout and proc.stderr == "", proc.stderr


def test_the_cli_does_not_import_click():
    # newer typer bundles its own copy of click and does not install click
    check = "import sys, defectfix.cli.app; print('click' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True,
                          timeout=120).stdout.strip() == "False"
