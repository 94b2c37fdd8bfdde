"""PSNR / SSIM against a cached reference (ReferenceImage) checked against scikit-image itself."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from defectfix.metrics import ReferenceImage, compare


def _oracle(reference, test):
    """scikit-image on the same arrays in float64: the computation ReferenceImage shortcuts."""
    a, b = reference.astype(np.float64), test.astype(np.float64)
    return (peak_signal_noise_ratio(a, b, data_range=1.0),
            structural_similarity(a, b, data_range=1.0, channel_axis=-1))


def _sparse_change(image, count, rng):
    test = image.copy()
    index = rng.choice(image.size, size=count, replace=False)
    test.reshape(-1)[index] = rng.uniform(size=count).astype(image.dtype)
    return test


@settings(max_examples=25, deadline=None)
@given(height=st.integers(7, 40), width=st.integers(7, 40), channels=st.integers(1, 3),
       count=st.integers(1, 30), seed=st.integers(0, 2 ** 16))
def test_reference_matches_scikit_image_on_sparse_differences(height, width, channels, count, seed):
    """Any shape from the smallest window up, changes anywhere (borders and corners included)."""
    rng = np.random.default_rng(seed)
    image = rng.uniform(size=(height, width, channels)).astype(np.float32)
    test = _sparse_change(image, min(count, image.size), rng)
    reference = ReferenceImage(image, dense_fraction=1.0)  # always the sparse path
    psnr_want, ssim_want = _oracle(image, test)
    got = reference.compare(test)
    if np.array_equal(image, test):  # the new values happened to equal the old ones
        assert got.psnr_db == math.inf and got.ssim == 1.0
        return
    assert got.psnr_db == pytest.approx(psnr_want, abs=1e-9)
    assert got.ssim == pytest.approx(ssim_want, abs=1e-10)


def test_reference_on_a_magnifier_sized_view_with_clustered_defects():
    """A 720 x 1280 view, defects in clusters and whole-pixel (three-channel) changes."""
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:720, 0:1280] / 100.0
    image = np.stack([0.5 + 0.4 * np.sin(xx + yy), 0.5 + 0.4 * np.cos(2 * xx), 0.3 + 0.2 * np.sin(3 * yy)],
                     axis=-1).astype(np.float32)
    test = image.copy()
    test[100:103, 200:204] = 1.0  # a hot cluster
    test[0, 0] = 0.0  # corner: only cropped windows
    test[rng.integers(0, 720, 500), rng.integers(0, 1280, 500), rng.integers(0, 3, 500)] = 0.0
    psnr_want, ssim_want = _oracle(image, test)
    got = ReferenceImage(image).compare(test)
    assert got.psnr_db == pytest.approx(psnr_want, abs=1e-9)
    assert got.ssim == pytest.approx(ssim_want, abs=1e-10)


def test_dense_differences_fall_back_to_the_full_computation():
    rng = np.random.default_rng(1)
    image = rng.uniform(size=(30, 40, 3)).astype(np.float32)
    test = np.clip(image + rng.normal(0, 0.05, image.shape), 0, 1).astype(np.float32)
    psnr_want, ssim_want = _oracle(image, test)
    got = ReferenceImage(image, dense_fraction=0.1).compare(test)
    assert got == compare(image, test)
    assert got.psnr_db == pytest.approx(psnr_want, abs=1e-12) and got.ssim == pytest.approx(ssim_want, abs=1e-12)


def test_identical_images_and_bad_input():
    image = np.random.default_rng(2).uniform(size=(9, 9, 3)).astype(np.float32)
    reference = ReferenceImage(image)
    same = reference.compare(image.copy())
    assert same.psnr_db == math.inf and same.ssim == 1.0
    with pytest.raises(ValueError, match="shape"):
        reference.compare(image[:8])
    with pytest.raises(ValueError, match="H, W >= 7"):
        ReferenceImage(image[:6])


@settings(max_examples=30, deadline=None)
@given(height=st.integers(7, 40), width=st.integers(7, 40), channels=st.integers(1, 3),
       noise=st.floats(1e-4, 0.3), strided=st.booleans(), seed=st.integers(0, 2 ** 16))
def test_dense_way_is_scikit_images_bit_for_bit(height, width, channels, noise, strided, seed):
    """The dense way reuses the reference's filters: the same floats as compare(), not just close."""
    rng = np.random.default_rng(seed)
    image = rng.uniform(size=(height, width, channels)).astype(np.float32)
    if strided:  # a view of another array: the layout must not change the sums
        image = np.ascontiguousarray(np.repeat(image, 2, axis=1))[:, ::2]
    test = np.clip(image + rng.normal(0, noise, image.shape), 0, 1).astype(np.float32)
    reference = ReferenceImage(image, dense_fraction=0.0)
    got = reference.compare(test)
    assert got == compare(image, test)
    psnr_want, ssim_want = _oracle(image, test)
    assert got.psnr_db == psnr_want and got.ssim == ssim_want
    assert reference.compare(test) == got  # the reference is not changed by a comparison


@pytest.mark.parametrize("count, dense_fraction", [(40, 0.1), (2000, 0.1), (40, 0.0)])
def test_compare_changes_is_compare_of_the_changed_image(count, dense_fraction):
    """Changes given as places and values (a defect map's) give compare()'s result on the image
    they make, the sparse way or, past dense_fraction, the dense way; places whose value is the
    reference's own are no change."""
    rng = np.random.default_rng(count)
    image = rng.uniform(size=(40, 50, 3)).astype(np.float32)
    flat = rng.choice(image.size, size=count, replace=False)
    rows, cols, chans = np.unravel_index(flat, image.shape)
    values = rng.uniform(size=count).astype(np.float32)
    values[::5] = image[rows[::5], cols[::5], chans[::5]]  # unchanged places
    test = image.copy()
    test[rows, cols, chans] = values
    reference = ReferenceImage(image, dense_fraction=dense_fraction)
    assert reference.compare_changes(rows, cols, chans, values) == reference.compare(test)
    if count > dense_fraction * image.size:  # the dense way: exactly scikit-image's
        assert reference.compare(test) == compare(image, test)
    same = reference.compare_changes(rows[::5], cols[::5], chans[::5], values[::5])
    assert same.psnr_db == math.inf and same.ssim == 1.0


@settings(max_examples=40, deadline=None)
@given(shape=st.tuples(st.integers(1, 30), st.integers(1, 30), st.integers(1, 3)), noise=st.floats(1e-6, 0.5),
       seed=st.integers(0, 2 ** 16))
def test_psnr_is_scikit_images_bit_for_bit(shape, noise, seed):
    from defectfix.metrics import psnr

    rng = np.random.default_rng(seed)
    image = rng.uniform(size=shape).astype(np.float32)
    test = np.clip(image + rng.normal(0, noise, shape), 0, 1).astype(np.float32)
    if np.array_equal(image, test):
        assert psnr(image, test) == math.inf
    else:
        assert psnr(image, test) == peak_signal_noise_ratio(image.astype(np.float64), test.astype(np.float64),
                                                            data_range=1.0)
    with pytest.raises(ValueError, match="shape"):
        psnr(image, test[:, :1] if shape[1] > 1 else np.concatenate([test, test], axis=1))


def test_window_means_of_an_equal_reference_give_the_same_comparisons():
    """A reference built from another's window_means (another process's) compares bit for bit
    as one that filters the image itself; means of the wrong shape are refused."""
    rng = np.random.default_rng(7)
    image = rng.random((20, 30, 3))
    made = ReferenceImage(image)
    given = ReferenceImage(image.copy(), window_means=tuple(m.copy() for m in made.window_means))
    test = image.copy()
    test[3, 4, 1] = 0.0
    test[10:12, 20, :] = 1.0
    assert given.compare(test) == made.compare(test)
    rows, cols, chans = np.nonzero(test != image)
    assert given.compare_changes(rows, cols, chans, test[rows, cols, chans]) == made.compare_changes(
        rows, cols, chans, test[rows, cols, chans])
    with pytest.raises(ValueError):
        ReferenceImage(image, window_means=(made.window_means[0][1:], made.window_means[1]))
