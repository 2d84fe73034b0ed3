"""Far-side plane constraint: far-leg markers restored on the near leg go back onto their plane."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.side_planes import far_side, lateral_medians, lateral_planes, snap_to_side_plane
from kinegait.stages.identify.subject_model import SubjectModel

# camera looking along +Z at a walkway 2.5 m away: s = X, w = Z - 2.5 (away from the camera), h = 1 - Y
ROI = {"centroid_m": [0.0, 0.0, 2.5], "walk_axis": [1.0, 0.0, 0.0], "lateral_axis": [0.0, 0.0, 1.0],
       "normal": [0.0, -1.0, 0.0], "offset_m": 1.0}


def _walk(n: int = 60) -> np.ndarray:
    """(n, 2, 3): a near marker on w = -0.07 and a far one on w = +0.07, walking along X."""
    rng = np.random.default_rng(1)
    x = np.linspace(-1.0, 1.0, n)
    pos = np.zeros((n, 2, 3))
    pos[:, 0] = np.stack([x, np.full(n, 0.5), np.full(n, 2.43)], -1)
    pos[:, 1] = np.stack([x + 0.1, np.full(n, 0.5), np.full(n, 2.57)], -1)
    pos[..., 2] += 0.003 * rng.standard_normal((n, 2))
    return pos


def _along_ray(p: np.ndarray, d_m: float) -> np.ndarray:
    return p * (np.linalg.norm(p, axis=-1, keepdims=True) + d_m) / np.linalg.norm(p, axis=-1, keepdims=True)


def test_far_points_restored_on_the_near_leg_go_back_onto_their_plane() -> None:
    truth = _walk()
    meas = truth.copy()
    bad = np.zeros(len(meas), bool)
    bad[10:16] = bad[40:44] = True  # legs crossing: the far marker took the near leg's surface
    meas[bad, 1] = _along_ray(meas[bad, 1], -0.14)
    meas[20, 1] = _along_ray(meas[20, 1], +0.12)  # behind its plane: not a near-surface error
    meas[5, 1] = np.nan
    before = meas.copy()
    out, moved = snap_to_side_plane(meas, ROI, [1], max_dev_m=0.05)
    np.testing.assert_array_equal(meas, before)  # the input is not modified
    assert moved[:, 1].sum() == bad.sum() and moved[bad, 1].all() and not moved[:, 0].any()
    err = np.linalg.norm(out[bad, 1] - truth[bad, 1], axis=-1)
    assert err.max() < 0.01, err  # on the plane, along the same ray (the centroid is kept)
    ray_in = meas[bad, 1] / np.linalg.norm(meas[bad, 1], axis=-1, keepdims=True)
    ray_out = out[bad, 1] / np.linalg.norm(out[bad, 1], axis=-1, keepdims=True)
    np.testing.assert_allclose(ray_in, ray_out, atol=1e-12)
    np.testing.assert_array_equal(out[20, 1], meas[20, 1])
    assert np.isnan(out[5, 1]).all()
    np.testing.assert_array_equal(out[:, 0], meas[:, 0])
    off, none = snap_to_side_plane(meas, ROI, [1], max_dev_m=0.0)
    assert not none.any() and np.array_equal(off, meas, equal_nan=True)


def test_lateral_medians_and_far_side() -> None:
    pos = _walk()
    med = lateral_medians(pos, ROI, min_frames=10)
    np.testing.assert_allclose(med, [-0.07, 0.07], atol=0.002)
    assert np.isnan(lateral_medians(pos[:5], ROI, min_frames=10)).all()
    labels = ["R_KNE", "L_KNE"]
    assert far_side(pos, labels, ("KNE",)) == "L"
    assert far_side(pos[:, ::-1], labels, ("KNE",)) == "R"
    assert far_side(pos[:, :1], ["R_KNE"], ("KNE",)) is None


def _drifting_walk(n: int = 80, drift_m: float = -0.16) -> np.ndarray:
    """(n, 2, 3): two far-leg markers 0.04 m apart laterally, the path drifting ``drift_m`` towards
    the camera over the walk (w = Z - 2.5)."""
    rng = np.random.default_rng(2)
    x = np.linspace(-1.2, 1.2, n)
    w0 = 0.07 + np.linspace(0.0, drift_m, n)
    pos = np.zeros((n, 2, 3))
    pos[:, 0] = np.stack([x, np.full(n, 0.5), 2.5 + w0], -1)
    pos[:, 1] = np.stack([x + 0.05, np.full(n, 0.9), 2.5 + w0 + 0.04], -1)
    pos[..., 2] += 0.003 * rng.standard_normal((n, 2))
    return pos


def test_lateral_planes_follow_the_drift_despite_near_leg_outliers() -> None:
    truth = _drifting_walk()
    meas = truth.copy()
    bad = np.zeros(len(meas), bool)
    bad[::5] = True  # 20 % of the frames restored on the near leg, 0.14 m too near
    meas[bad] = _along_ray(meas[bad], -0.14)
    planes = lateral_planes(meas, ROI, min_frames=10, drift=True)
    line = 0.07 + np.linspace(0.0, -0.16, 80)
    w_true = np.stack([line, line + 0.04], -1)  # without the 3 mm noise
    assert planes.shape == (80, 2)
    np.testing.assert_allclose(planes, w_true, atol=0.004)
    flat = lateral_planes(meas, ROI, min_frames=10)  # the median plane (version 1.15)
    np.testing.assert_allclose(flat, np.broadcast_to(lateral_medians(meas, ROI, 10), (80, 2)))
    assert np.abs(flat - w_true).max() > 0.07  # which a drifting walk's ends are far from
    assert np.isnan(lateral_planes(meas[:5], ROI, min_frames=10, drift=True)).all()


def test_drifting_plane_keeps_right_points_and_moves_the_near_leg_ones() -> None:
    """A walk crossing the walkway: the median plane pushed right far-leg points of the walk's ends
    back (too far) and missed near-leg points within ``max_dev_m`` of it; the drifting plane does not."""
    truth = _drifting_walk()
    meas = truth.copy()
    bad = np.zeros(len(meas), bool)
    bad[[3, 4, 30, 31, 60, 61, 76, 77]] = True  # legs crossing: the far markers on the near leg
    meas[bad] = _along_ray(meas[bad], -0.12)

    def err(drift: bool) -> tuple[np.ndarray, np.ndarray]:
        out, moved = snap_to_side_plane(meas, ROI, [0, 1], max_dev_m=0.05, drift=drift)
        return np.linalg.norm(out - truth, axis=-1), moved

    e_med, m_med = err(False)
    e_drift, m_drift = err(True)
    assert e_med[~bad].max() > 0.05 and m_med[~bad].any()  # version 1.15: right points pushed away
    assert e_med[bad].max() > 0.1  # ... and near-leg points left where they are
    assert not m_drift[~bad].any() and m_drift[bad].all()
    assert e_drift.max() < 0.012, e_drift.max()


@pytest.fixture(scope="module")
def crossing_walk(simulated_walk):
    return simulated_walk(pattern="healthy", seed=3, n_strides=2, camera={"distance_m": 2.6})


def test_plane_constraint_removes_the_far_leg_depth_outliers_of_a_simulated_walk(crossing_walk) -> None:
    """The far knee and foot markers, restored on the near leg where the legs cross, were 70-150 mm
    too near (95th percentile 80 mm on this walk); with the constraint it is 15 mm."""
    w = crossing_walk

    def far_err(cfg: dict) -> np.ndarray:
        mk = SubjectModel(cfg).run(w["ctx"], frames=w["frames"], blobs=w["blobs"], scene=w["scene"])["markers"]
        cols = [j for j, n in enumerate(mk.labels) if n[2:] in ("KNE", "ANK", "HEE", "TOE")
                and n[0] == far_side(np.asarray(mk.position_m), list(mk.labels))]
        d = np.linalg.norm(np.asarray(mk.position_m)[:, cols] - w["pos"][:, cols], axis=-1) * 1000
        return d[np.isfinite(d) & w["vis"][:, cols]]

    off, on = far_err({"far_plane_max_dev_mm": 0}), far_err({})
    assert np.percentile(off, 95) > 40, np.percentile(off, 95)  # the defect is present without it
    assert np.percentile(on, 95) < 25 and np.median(on) <= np.median(off) + 0.5, (np.percentile(on, 95),
                                                                                    np.median(on), np.median(off))


def test_far_leg_plane_follows_a_real_walk_across_the_walkway(simulated_walk, realgait_dir) -> None:
    """Version 1.16: realgait s26 crosses the walkway by 0.19 m. Onto the trial-median plane
    (version 1.15) its far ankle and knee, restored right late in the walk, were pushed 6-10 cm too
    far, 3-6 cm off in the image plane (the sagittal knee angle 5-10 deg off); the drifting plane
    keeps them."""
    motion = realgait_dir / "c3dorg" / "s26_Capture0002.npz"
    if not motion.is_file():
        pytest.skip(f"{motion} not found")
    w = simulated_walk(motion=str(motion), seed=3)

    def far_xy_p95(cfg: dict) -> float:
        mk = SubjectModel(cfg).run(w["ctx"], frames=w["frames"], blobs=w["blobs"], scene=w["scene"])["markers"]
        side = far_side(np.asarray(mk.position_m), list(mk.labels))
        cols = [mk.labels.index(f"{side}_{p}") for p in ("KNE", "ANK")]
        right = np.linalg.norm(np.asarray(mk.centroid_px, np.float64)[:, cols] - w["px"][:, cols], axis=-1) < 2.0
        d = np.linalg.norm(np.asarray(mk.position_m)[:, cols, :2] - w["pos"][:, cols, :2], axis=-1) * 1000
        assert right.sum() > 100
        return float(np.percentile(d[right], 95))

    flat, drift = far_xy_p95({"far_plane_drift": False}), far_xy_p95({})
    assert flat > 30, flat  # the defect is present with the median plane
    assert drift < 20, (drift, flat)
