"""The P builder's native ray binner (defectfix.projection ``binner=``, solvers.native.pair_runs_csr)
gives the NumPy sort's P bit for bit."""

import numpy as np
import pytest

from defectfix.projection import build_projection
from defectfix.pupils import default_binner, projection_for
from solvers import native

pytestmark = pytest.mark.skipif(not native.build_available(), reason="native construction kernels not built")


@pytest.mark.parametrize("pupil,samples,shape", [((0.0, 0.0), 64, None), ((0.43, -0.61), 64, (31, 57)),
                                                 ((-0.2, 0.35), 16, None), ((0.1, 0.1), 100, (20, 30))])
def test_the_native_binner_builds_the_same_P(small_geometry, pupil, samples, shape):
    options = {"pupil_offset_mm": pupil, "pupil_samples": samples, "retina_shape": shape, "cache": False}
    numpy_P = build_projection(small_geometry, **options).matrix
    native_P = build_projection(small_geometry, binner=native.pair_runs_csr, **options).matrix
    assert native_P.shape == numpy_P.shape and native_P.nnz == numpy_P.nnz
    for name in ("indptr", "indices", "data"):
        a, b = getattr(native_P, name), getattr(numpy_P, name)
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert native_P.has_canonical_format


def test_the_prototype_P_is_the_same_and_projection_for_uses_the_native_binner(prototype):
    assert default_binner() is native.pair_runs_csr
    pupil = np.array([[0.12, -0.07]])
    via_pupils = projection_for(prototype, pupil, cache=False).matrix
    by_numpy = build_projection(prototype, pupil_offset_mm=tuple(pupil[0]), cache=False).matrix
    assert (via_pupils != by_numpy).nnz == 0
    np.testing.assert_array_equal(via_pupils.indices, by_numpy.indices)


def test_a_rotated_lens_grid_ignores_the_binner(small_geometry):
    rotated = small_geometry.replace(microlens_rotation_rad=0.01)
    calls = []

    def binner(row_keys, col_keys):  # pragma: no cover - must not be called
        calls.append(1)
        return native.pair_runs_csr(row_keys, col_keys)

    P = build_projection(rotated, retina_shape=(10, 12), cache=False, binner=binner).matrix
    assert not calls and P.nnz > 0
