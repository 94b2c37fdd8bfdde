"""Solver plug-ins through the ``defectfix.solvers`` entry-point group.

The example plug-in is the code block of docs/solvers.md, installed the way pip installs a
distribution: a module plus a ``.dist-info`` directory with ``METADATA`` and
``entry_points.txt`` on ``sys.path``, which ``importlib.metadata`` reads.
"""

from __future__ import annotations

import json
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import lsq_linear

import solvers
from solvers import SolverPluginWarning, plugins
from solvers.errors import ProblemError

DOC = Path(__file__).resolve().parents[1] / "docs" / "solvers.md"


def _example_source() -> str:
    match = re.search(r"```python\n(# landweber_plugin\.py\n.*?)```", DOC.read_text(), re.S)
    assert match, "docs/solvers.md lost its example plug-in"
    return match.group(1)


@pytest.fixture
def site(tmp_path, monkeypatch):
    """A fresh site directory on sys.path; every plug-in registered from it is removed after."""
    before = set(solvers.available())
    modules = set(sys.modules)
    monkeypatch.syspath_prepend(str(tmp_path))
    plugins._reset()
    yield tmp_path
    for name in set(solvers.available()) - before:
        solvers.unregister(name)
    for name in set(sys.modules) - modules:
        sys.modules.pop(name, None)
    plugins._reset()


def _install(site: Path, dist: str, modules: dict, entry_points: dict) -> None:
    for name, source in modules.items():
        (site / f"{name}.py").write_text(source)
    info = site / f"{dist}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    lines = "".join(f"{k} = {v}\n" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[{plugins.ENTRY_POINT_GROUP}]\n{lines}")


def _install_example(site: Path) -> None:
    _install(site, "landweber_plugin", {"landweber_plugin": _example_source()},
             {"landweber": "landweber_plugin:Landweber"})


def _problem(seed=0):
    rng = np.random.default_rng(seed)
    dense = rng.uniform(0, 1, (30, 20)) * (rng.uniform(size=(30, 20)) < 0.4)
    mask = rng.uniform(size=(20, 3)) < 0.2
    values = np.where(mask, 1.0, 0.0)
    target = dense @ rng.uniform(-0.3, 1.3, (20, 3)) + 0.2 * rng.standard_normal((30, 3))
    return dense, solvers.Problem(sp.csr_array(dense), target, mask, values)


def test_installed_example_plugin_is_found_and_used(site):
    _install_example(site)
    assert "landweber" in solvers.available()
    assert plugins.plugin_status()["landweber"] == "loaded"
    dense, problem = _problem()
    step = 1.0 / np.linalg.norm(dense, 2) ** 2
    result = solvers.solve(problem, method="landweber", max_iter=20000, tol=1e-12, step=step)
    assert result.method == "landweber" and result.stop_reason == "tol"
    x = result.x
    np.testing.assert_array_equal(x[problem.fixed_mask], 1.0)
    assert np.all((x >= 0) & (x <= 1))
    optimum = 0.0  # lsq_linear on the free columns, per channel
    for ch in range(3):
        free = ~problem.fixed_mask[:, ch]
        rhs = problem.target[:, ch] - dense[:, ~free] @ problem.fixed_values[~free, ch]
        optimum += 0.5 * np.sum(lsq_linear(dense[:, free], rhs, bounds=(0, 1), method="bvls",
                                           tol=1e-14).fun ** 2)
    assert (result.objective - optimum) / optimum < 1e-4
    stopped = solvers.solve(problem, method="landweber", max_iter=50, tol=0.0,
                            callback=lambda info: info["iteration"] == 4)
    assert stopped.stop_reason == "callback" and stopped.iterations == 4


def test_get_loads_plugins_on_demand(site):
    _install_example(site)
    factory = solvers.get("landweber")  # no available() call first
    assert factory.__name__ == "Landweber"


def test_cli_correct_runs_the_plugin(site, tmp_path_factory, small_geometry):
    from typer.testing import CliRunner

    from defectfix.cli import app
    from defectfix.defects import DefectMap
    from defectfix.images import save_png16

    _install_example(site)
    work = tmp_path_factory.mktemp("cli")
    geometry_file = work / "small.toml"
    small_geometry.to_file(geometry_file)
    image = work / "view.png"
    save_png16(image, np.random.default_rng(0).uniform(size=(90, 160, 3)))
    defects = work / "defects.json"
    DefectMap.simulate(small_geometry.display_width_px, small_geometry.display_height_px,
                       density_multiplier=10, seed=1).write(defects)
    out = work / "out"
    result = CliRunner().invoke(app, [
        "correct", "--image", str(image), "--defects", str(defects), "--geometry",
        str(geometry_file), "--solver", "landweber", "--iterations", "5", "--out", str(out),
    ])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["solver"]["method"] == "landweber"
    assert metrics["solver"]["iterations"] == 5


BROKEN = {
    "broken_import": "raise ImportError('this plug-in needs a library that is not installed')\n",
    "not_callable": "SOLVER = 42\n",
}


def test_broken_plugins_warn_and_do_not_crash(site):
    _install(site, "broken_plugins", BROKEN, {
        "broken-import": "broken_import:Solver",
        "not-callable": "not_callable:SOLVER",
        "sart": "landweber_plugin:Landweber",  # takes a built-in name
        "missing-attr": "not_callable:Nothing",
    })
    _install_example(site)
    with pytest.warns(SolverPluginWarning) as caught:
        names = solvers.available()
    messages = "\n".join(str(w.message) for w in caught)
    assert "'broken-import' (broken_import:Solver) was skipped: importing it raised ImportError: " \
           "this plug-in needs a library" in messages
    assert "'not-callable' (not_callable:SOLVER) was skipped: 42 is not callable" in messages
    assert "'sart' (landweber_plugin:Landweber) was skipped: a solver of that name is already " \
           "registered" in messages
    assert "'missing-attr'" in messages
    assert "landweber" in names and "sart" in names and "broken-import" not in names
    assert solvers.get("sart") is solvers.SART
    status = plugins.plugin_status()
    assert status["landweber"] == "loaded" and status["broken-import"].startswith("skipped")
    _, problem = _problem()
    assert solvers.solve(problem, method="sart", max_iter=3).iterations == 3
    with pytest.raises(ProblemError, match="unknown solver 'broken-import'"):
        solvers.solve(problem, method="broken-import")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # loaded once: no new warnings
        solvers.available()


def test_reload_picks_up_a_plugin_installed_later(site):
    assert "landweber" not in solvers.available()
    _install_example(site)
    assert "landweber" not in solvers.available()  # scanned once
    status = solvers.load_plugins(reload=True)
    assert status["landweber"] == "loaded" and "landweber" in solvers.available()
