"""Shared fixtures. The projection cache goes to a per-session temporary directory."""

import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import settings

from defectfix.optics import DisplayGeometry

# CI (.ci/run sets HYPOTHESIS_PROFILE=ci) draws the same examples on every run, so that a red run
# can be reproduced and a green one is not luck; development runs draw new ones each time.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory):
    old = os.environ.get("DEFECTFIX_CACHE_DIR")
    os.environ["DEFECTFIX_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    yield
    if old is None:
        os.environ.pop("DEFECTFIX_CACHE_DIR", None)
    else:
        os.environ["DEFECTFIX_CACHE_DIR"] = old


def _native_isas() -> tuple:
    from solvers import native

    return native.isas() or ("baseline",)


@pytest.fixture(params=_native_isas())
def isa(request):
    """Each instruction-set path of the native kernels this CPU offers, restored afterwards."""
    from solvers import native

    before = native.isa()
    native.set_isa(request.param)
    yield request.param
    native.set_isa(before)


@pytest.fixture(params=[1, 2])
def nthreads(request):
    """The native kernels on 1 and on 2 threads, restored afterwards."""
    from solvers import native

    before = native.threads()
    native.set_threads(request.param)
    yield request.param
    native.set_threads(before)


@pytest.fixture(scope="session")
def prototype():
    return DisplayGeometry.prototype()


@pytest.fixture(scope="session")
def small_geometry():
    """The prototype's optics on a coarse 160 x 90 panel (12 px per elemental image): fast."""
    return DisplayGeometry.prototype().replace(display_width_px=160, display_height_px=90, name="small")


@pytest.fixture(scope="session")
def prototype_projection(prototype):
    from defectfix.projection import build_projection

    return build_projection(prototype)


def smooth_view(height=288, width=512):
    """A smooth, band-limited colour test image (sums of low-frequency cosines)."""
    v, u = np.meshgrid(np.linspace(0, 1, height), np.linspace(0, 1, width), indexing="ij")
    channels = [
        0.5 + 0.3 * np.cos(2 * np.pi * (1.5 * u + 0.5 * v)),
        0.5 + 0.3 * np.sin(2 * np.pi * (0.7 * u - 1.2 * v) + 0.4),
        0.5 + 0.2 * np.cos(2 * np.pi * 2.0 * u) * np.cos(2 * np.pi * 1.0 * v),
    ]
    return np.stack(channels, axis=-1).astype(np.float32)


def run_cli(*args, cwd=None, check=True):
    """``python -m defectfix ARGS`` in a subprocess (a wide terminal); raises on a non-zero exit
    when ``check``, showing both streams."""
    proc = subprocess.run([sys.executable, "-m", "defectfix", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=300, env={**os.environ, "COLUMNS": "200"})
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}")
    return proc
