"""Far-side plane constraint: far-leg markers restored on the near leg go back onto their plane."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.side_planes import far_side, lateral_medians, snap_to_side_plane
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
