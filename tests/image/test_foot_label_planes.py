"""subject-model 1.10: the feet are labelled again on the foot labels' lateral planes.

Near the image edge the rays are oblique, so a far-foot marker restored on the near foot also
looks centimetres behind its foot; at the walk's exit the right heel label then moved onto a left
foot marker for the last stance (its stride read 0.26 m short)."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.foot_model import foot_label_planes, label_plane_coords
from kinegait.stages.identify.subject_model import LABELS, SubjectModel


def test_label_plane_coords_moves_points_along_their_rays_onto_each_plane() -> None:
    rng = np.random.default_rng(1)
    cam = np.array([0.3, -2.7, 0.9])
    fwd = rng.uniform([-1.0, -0.2, 0.0], [2.0, 0.1, 0.3], size=(4, 5, 3))
    planes = np.array([-0.12, -0.08, -0.12, 0.0, 0.05, np.nan])
    out = label_plane_coords(fwd, planes, cam)
    assert out.shape == (4, 5, 6, 3)
    np.testing.assert_allclose(out[..., :5, 1], np.broadcast_to(planes[:5], (4, 5, 5)), atol=1e-12)
    # on the ray from the camera through the restored point
    rel, moved = fwd - cam, out[..., :5, :] - cam
    cross = np.cross(rel[..., None, :], moved)
    np.testing.assert_allclose(cross, 0.0, atol=1e-12)
    np.testing.assert_allclose(out[..., 5, :], fwd, atol=1e-12)  # no plane: the restored coordinates


def test_foot_label_planes_are_median_lateral_positions() -> None:
    t_n, b_n = 30, 8
    fwd = np.zeros((t_n, b_n, 3))
    fwd[..., 1] = np.arange(b_n) * 0.01  # candidate b at w = b cm
    lab = np.full((t_n, 14), -1)
    lab[:, 5] = 3  # R_HEE always on candidate 3
    lab[:20, 12] = 6  # L_HEE on candidate 6 in most frames, candidate 2 in the others
    lab[20:, 12] = 2
    lab[:5, 4] = 1  # R_ANK: too few frames
    planes = foot_label_planes(fwd, lab)
    assert planes[1] == pytest.approx(0.03) and planes[4] == pytest.approx(0.06)
    assert np.isnan(planes[0]) and np.isnan(planes[[2, 3, 5]]).all()


EXIT_SPEC = {"pattern": "hemiparetic", "seed": 403, "subject": "S05", "anthropometry": {"height_m": 1.6637},
             "affected_side": "L", "n_strides": 4}


@pytest.fixture(scope="module")
def exit_walk(simulated_walk):
    # hemiparetic, 4 strides: the subject is still in the image at the end, the right foot landing
    # at the image edge in front of the left one (tuning cohort seed 0, subject S05, trial T04).
    # The scene of walkway-roi 1.0 (wedge beta / 2), which cut markers in the image's outer
    # columns: the scene where 1.9's exit mislabel shows (with the sensor's wedge, 1.1, it does not)
    return simulated_walk(clean={"wedge": "beta"}, **EXIT_SPEC)


def _right_heel_errors(walk, cfg: dict) -> tuple[int, int]:
    m = SubjectModel(cfg).run(walk["ctx"], frames=walk["frames"], blobs=walk["blobs"], scene=walk["scene"])["markers"]
    j = LABELS.index("R_HEE")
    last = slice(-15, None)
    err = np.linalg.norm(m.centroid_px[last, j] - walk["px"][last, j], axis=-1)
    seen = walk["vis"][last, j]
    return int((seen & ~(err < 3)).sum()), int(seen.sum())


def test_exit_right_heel_stays_on_the_right_heel(exit_walk) -> None:
    wrong_new, seen = _right_heel_errors(exit_walk, {})
    wrong_old, _ = _right_heel_errors(exit_walk, {"foot_label_planes": False})
    assert seen >= 10
    assert wrong_old >= 8  # version 1.9: the label sat on the left foot's marker in the final stance
    assert wrong_new <= 2


def test_exit_right_heel_with_the_sensor_wedge(simulated_walk) -> None:
    """walkway-roi 1.1 keeps the image's outer columns: the exit's right heel is labelled by 1.9 and 1.10 alike."""
    walk = simulated_walk(**EXIT_SPEC)
    for cfg in ({}, {"foot_label_planes": False}):
        wrong, seen = _right_heel_errors(walk, cfg)
        assert seen >= 10 and wrong <= 2, cfg
