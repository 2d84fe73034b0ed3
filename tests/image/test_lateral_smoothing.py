"""Step 2e (subject-model 1.36): a point far off its marker's running lateral median moves along its ray onto it."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.side_planes import onto_lateral_planes, running_lateral_median
from kinegait.stages.common.walkway import to_floor_coords
from kinegait.stages.identify.subject_model import SubjectModel

# camera looking along +Z at a walkway 2.5 m away: s = X, w = Z - 2.5 (away from the camera), h = 1 - Y
ROI = {"centroid_m": [0.0, 0.0, 2.5], "walk_axis": [1.0, 0.0, 0.0], "lateral_axis": [0.0, 0.0, 1.0],
       "normal": [0.0, -1.0, 0.0], "offset_m": 1.0}


def _marker(n: int = 40, drift_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 1, 3) a marker walking along X at w = -0.07 (+ a linear drift), and its times (30 Hz)."""
    x = np.linspace(-1.0, 1.0, n)
    z = 2.43 + np.linspace(0.0, drift_m, n)
    return np.stack([x, np.full(n, 0.5), z], -1)[:, None, :], np.arange(n) / 30.0


def test_running_median_drops_short_depth_jumps_and_keeps_the_drift() -> None:
    truth, t = _marker(drift_m=0.06)
    meas = truth.copy()
    meas[20:22, 0] *= 1.012  # two frames restored ~3 cm too far along their ray
    meas[30, 0] = np.nan
    before = meas.copy()
    w_ref = running_lateral_median(meas, ROI, t, half_window_s=0.15)
    np.testing.assert_array_equal(meas, before)  # the input is not modified
    w_true = to_floor_coords(ROI, truth)[..., 1]
    inner = np.r_[6:29, 32:34]  # a drift is followed wherever the window is symmetric
    # within two frames' drift (the two jumps in a window shift the median by up to two ranks)
    np.testing.assert_allclose(w_ref[inner], w_true[inner], atol=0.0035)
    assert np.isnan(w_ref[30, 0])  # not found: no plane
    out = onto_lateral_planes(meas, ROI, w_ref)
    err = np.linalg.norm(out - truth, axis=-1)[inner]
    assert err.max() < 0.005, err.max()  # the 3 cm jumps are gone
    # with a threshold only the jumps move: the other points keep their own (here: true) depth
    only = onto_lateral_planes(meas, ROI, w_ref, min_dev_m=0.008)
    moved = ~np.isclose(only, meas, atol=1e-12, equal_nan=True).all(axis=-1)[:, 0]
    assert moved.nonzero()[0].tolist() == [20, 21], moved.nonzero()
    np.testing.assert_allclose(only[20:22], out[20:22], atol=1e-12)
    ray_in = meas / np.linalg.norm(meas, axis=-1, keepdims=True)
    ray_out = out / np.linalg.norm(out, axis=-1, keepdims=True)
    np.testing.assert_allclose(ray_in[np.isfinite(ray_in)], ray_out[np.isfinite(ray_out)], atol=1e-12)
    assert np.isnan(out[30]).all()


def test_too_few_samples_or_no_window_leave_points_where_they_are() -> None:
    truth, t = _marker(n=12)
    meas = truth.copy()
    meas[::2, 0] = np.nan  # every other frame missing: 2-3 samples in a +-2 frame window
    w_ref = running_lateral_median(meas, ROI, t, half_window_s=2 / 30, min_samples=4)
    assert np.isnan(w_ref).all()
    out = onto_lateral_planes(meas, ROI, w_ref)
    np.testing.assert_array_equal(out, meas)
    w0 = running_lateral_median(truth, ROI, t, half_window_s=0.0)  # off: each point's own plane
    np.testing.assert_allclose(onto_lateral_planes(truth, ROI, w0), truth, atol=1e-12)


@pytest.mark.parametrize("min_dev_mm", [0.0, 8.0])
def test_identify_labels_are_unchanged_and_points_stay_on_their_rays(simulated_walk, min_dev_mm: float) -> None:
    """The step moves positions only: the labels and centroids of version 1.35 stay, each point
    stays on its pixel's ray, and the labelled markers' 95th-percentile 3-D error falls."""
    w = simulated_walk(pattern="healthy", seed=3, n_strides=2, camera={"distance_m": 2.6})

    def run(cfg: dict):
        return SubjectModel(cfg).run(w["ctx"], frames=w["frames"], blobs=w["blobs"], scene=w["scene"])["markers"]

    off, on = run({"lateral_median_s": 0}), run({"lateral_median_min_dev_mm": min_dev_mm})
    np.testing.assert_array_equal(np.asarray(off.centroid_px), np.asarray(on.centroid_px))
    p0, p1 = np.asarray(off.position_m), np.asarray(on.position_m)
    np.testing.assert_array_equal(np.isfinite(p0), np.isfinite(p1))
    found = np.isfinite(p0[..., 0])
    r0 = p0[found] / np.linalg.norm(p0[found], axis=-1, keepdims=True)
    r1 = p1[found] / np.linalg.norm(p1[found], axis=-1, keepdims=True)
    np.testing.assert_allclose(r0, r1, atol=1e-9)
    moved = np.linalg.norm(p1 - p0, axis=-1)[found]
    # the step does something: every point (0 mm) or the outliers (8 mm) move
    assert (moved > 0.002).mean() > (0.1 if min_dev_mm == 0 else 0.005), (moved > 0.002).mean()
    right = found & (np.linalg.norm(np.asarray(on.centroid_px, np.float64) - w["px"], axis=-1) < 2.0) & w["vis"]
    e0 = np.linalg.norm(p0 - w["pos"], axis=-1)[right]
    e1 = np.linalg.norm(p1 - w["pos"], axis=-1)[right]
    assert np.percentile(e1, 95) < np.percentile(e0, 95), (np.percentile(e1, 95), np.percentile(e0, 95))
