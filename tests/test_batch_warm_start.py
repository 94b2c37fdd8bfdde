"""A batch's fixed costs: the parent resamples every view once for its pool (JobContext's
panels_dir), the workers load it instead of resampling, and nothing of it is left behind."""

import dataclasses

import numpy as np
import pytest

from defectfix.batch import BatchSettings, load_views, run_batch
from defectfix.batch.backends import JobContext
from defectfix.batch.jobs import remove_partial
from defectfix.defects import DefectMap
from defectfix.resample import resample_view
from spec_helpers import fixed_sart


@pytest.fixture(scope="module")
def setup(small_geometry):
    views = {name: np.asarray(view, dtype=np.float32)
             for name, view in load_views(test_images="astronaut,rocket", geometry=small_geometry).items()}
    return BatchSettings(geometry=small_geometry, spec=fixed_sart(2)), views


def test_shared_panels_are_loaded_not_resampled_and_equal_resampling(setup, tmp_path, monkeypatch):
    settings, views = setup
    parent = JobContext(settings, views, str(tmp_path), panels_dir=str(tmp_path))
    worker = dataclasses.replace(parent, _panels={})  # what a pool process unpickles
    parent.share_panels()
    assert sorted(p.name for p in tmp_path.glob("*.np*")) == [
        "astronaut.magnifier.npz", "astronaut.npy", "rocket.magnifier.npz", "rocket.npy"]
    import defectfix.pipeline as pipeline

    made = {name: pipeline.magnifier_state(view, 90, 160) for name, view in views.items()}
    pipeline._MAGNIFIER_REFERENCES.clear()  # as in a fresh worker
    monkeypatch.setattr("defectfix.resample.resample_view", lambda *a, **k: pytest.fail("resampled"))
    for name, view in views.items():
        # the oracle: resample_view itself (the monkeypatch replaced the module attribute only)
        assert np.array_equal(worker.panel(name), resample_view(view, settings.geometry))
    monkeypatch.setattr("skimage.transform.resize", lambda *a, **k: pytest.fail("resized"))
    for name, view in views.items():  # primed by panel(): the parent's clean view and means
        got = pipeline.magnifier_state(view, 90, 160)
        for key in ("clean", "ux", "uxx"):
            assert np.array_equal(got[key], made[name][key])


def test_a_missing_shared_panel_is_resampled(setup, tmp_path):
    settings, views = setup
    context = JobContext(settings, views, str(tmp_path), panels_dir=str(tmp_path / "empty"))
    assert np.array_equal(context.panel("rocket"), resample_view(views["rocket"], settings.geometry))


def test_pool_batch_leaves_no_shared_panels_and_stale_ones_are_removed(setup, tmp_path):
    settings, views = setup
    maps = tmp_path / "maps"
    maps.mkdir()
    for i in range(3):
        DefectMap.simulate(settings.geometry.display_width_px, settings.geometry.display_height_px,
                           density_multiplier=20, seed=i).write(maps / f"p{i}.json")
    out = tmp_path / "out"
    summary = run_batch(maps, {"astronaut": views["astronaut"]}, out, settings, backend="local", workers=2, worst=1)
    assert summary.counts["ran"] == 3 and summary.counts["errors"] == 0
    assert not list(out.glob(".*.tmp-*"))
    stale = out / ".warm.tmp-killed"
    stale.mkdir()
    (stale / "astronaut.npy").write_bytes(b"x")
    assert remove_partial(out) == 0 and not stale.exists()  # removed, not counted as a job
