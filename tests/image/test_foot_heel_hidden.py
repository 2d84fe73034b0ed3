"""subject-model 1.11: a hidden heel leaves its label empty; foot label planes follow a drifting path.

On the render of a real walk (c3dorg s09) the left heel is out of view for the last half second and
the subject drifts 0.12 m across the walkway. Version 1.10 moved the left foot's markers onto the
trial-median planes 0.1 m away from them, the shank then read 13 % short, and calling the ankle
"heel" (with the ankle label left empty) escaped the shank term: L_HEE sat on the ankle and one
step read 7 % long."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.foot_model import foot_label_planes, label_feet, label_plane_coords
from kinegait.stages.common.side_planes import theil_sen_slope
from kinegait.stages.common.subject_estimate import heel_knee_distance
from kinegait.stages.identify.subject_model import SubjectModel

FOOT = ["R_ANK", "R_HEE", "R_TOE", "L_ANK", "L_HEE", "L_TOE"]
MODEL = {"heights_m": {4: 0.052, 5: 0.055, 6: 0.053}, "AH": 0.072, "AT": 0.118, "HT": 0.187, "KA": 0.526,
         "KH": 0.546}
KNEE_L = (1.548, 0.520)  # sagittal (forward, h), m


def _feet(fc: np.ndarray, knees: tuple, heel_knee_cost: float) -> list[str]:
    labels, _ = label_feet(fc, MODEL, -0.004, knees, far_lateral_cost=0.5, toe_behind_cost=1.0,
                           heel_knee_cost=heel_knee_cost)
    return [FOOT[i] for i in labels]


# floor coordinates (forward, w, h), m: right heel and toe (right ankle hidden), left ankle and toe
# (left heel hidden); the left knee-ankle distance reads 0.456 m for a 0.526 m shank
HEEL_HIDDEN = np.array([[1.712, 0.050, 0.062], [1.898, -0.005, 0.070],
                        [1.451, 0.125, 0.074], [1.560, 0.131, 0.078]])


@pytest.mark.parametrize("knee_r", [None, (1.863, 0.590)])
def test_hidden_heel_leaves_the_heel_label_empty_and_the_ankle_ankle(knee_r) -> None:
    got = _feet(HEEL_HIDDEN, (knee_r, KNEE_L), heel_knee_cost=1.0)
    assert got[2] == "L_ANK" and got[3] == "L_TOE"
    assert "L_HEE" not in got
    assert got[:2] == ["R_HEE", "R_TOE"]  # a heel whose ankle is hidden is still a heel
    # version 1.10 (no knee term for a heel without its ankle): the ankle was called the heel
    assert _feet(HEEL_HIDDEN, (knee_r, KNEE_L), heel_knee_cost=0.0)[2] == "L_HEE"


def test_heel_without_ankle_at_the_knee_heel_distance_stays_heel() -> None:
    knee = np.array([1.50, 0.55])
    ankle = knee + np.array([-0.01, -0.495])
    model = {**MODEL, "KA": 0.495, "AH": 0.07, "AT": 0.15, "HT": 0.21}
    model.pop("KH")  # not measured: the heel square to the shank
    heel, toe = ankle + np.array([-0.065, -0.025]), ankle + np.array([0.145, -0.035])
    fc = np.array([[heel[0], 0.12, heel[1]], [toe[0], 0.13, toe[1]]])
    labels, _ = label_feet(fc, model, -0.004, (None, tuple(knee)), far_lateral_cost=0.5, toe_behind_cost=1.0,
                           heel_knee_cost=1.0)
    assert [FOOT[i] for i in labels] == ["L_HEE", "L_TOE"]
    assert heel_knee_distance(model) == pytest.approx(np.hypot(0.495, 0.07))
    assert heel_knee_distance(MODEL) == pytest.approx(0.546)


def _drifting_left_ankle(t_n: int = 120) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    fwd = np.zeros((t_n, 3, 3))
    drift = np.linspace(0.0, 0.12, t_n)  # the path crosses the walkway
    fwd[:, 0, 1] = drift  # candidate 0: the left ankle
    fwd[:, 1, 1] = -0.05  # candidate 1: the right ankle, straight
    lab = np.full((t_n, 14), -1)
    lab[:, 11] = 0
    lab[:, 4] = 1
    return fwd, lab, drift


def test_foot_label_planes_follow_a_drifting_path() -> None:
    fwd, lab, drift = _drifting_left_ankle()
    whole = foot_label_planes(fwd, lab)  # version 1.10: one plane per label for the trial
    assert whole.shape == (6,) and whole[3] == pytest.approx(np.median(drift))
    assert np.abs(whole[3] - drift).max() > 0.05  # what 1.10 did at the ends of the walk
    lines = foot_label_planes(fwd, lab, drift=True)
    assert lines.shape == (120, 6)
    np.testing.assert_allclose(lines[:, 3], drift, atol=1e-9)
    np.testing.assert_allclose(lines[:, 0], -0.05, atol=1e-12)
    assert np.isnan(lines[:, [1, 2, 4, 5]]).all()  # labels never found


def test_drift_is_not_led_by_a_run_of_wrong_labels() -> None:
    fwd, lab, drift = _drifting_left_ankle()
    fwd = np.concatenate([fwd, np.zeros((120, 1, 3))], axis=1)
    fwd[:, 3, 1] = -0.05  # candidate 3: a right-foot marker
    lab[-20:, 11] = 3  # the exit: L_ANK on the right foot in the first labelling (1/6 of the frames)
    lines = foot_label_planes(fwd, lab, drift=True)
    # the trend of the 100 right frames holds through the exit, 0.17 m away from the wrong labels
    assert np.abs(lines[:, 3] - drift).max() < 0.01


def test_theil_sen_slope() -> None:
    rng = np.random.default_rng(5)
    x = np.arange(400.0)
    y = 0.002 * x + rng.normal(0, 0.005, x.size)
    y[::5] += 0.5  # 20 % outliers
    assert theil_sen_slope(x, y) == pytest.approx(0.002, abs=1e-4)
    assert theil_sen_slope(np.ones(5), np.arange(5.0)) == 0.0


def test_label_plane_coords_per_frame_planes() -> None:
    rng = np.random.default_rng(3)
    cam = np.array([0.3, -2.7, 0.9])
    fwd = rng.uniform([-1.0, -0.2, 0.0], [2.0, 0.1, 0.3], size=(4, 5, 3))
    planes = np.tile(np.array([-0.12, -0.08, -0.12, 0.0, 0.05, np.nan]), (4, 1))
    planes[:, 3] = [0.0, 0.03, 0.06, 0.09]
    out = label_plane_coords(fwd, planes, cam)
    np.testing.assert_allclose(out[..., 3, 1], np.broadcast_to(planes[:, 3, None], (4, 5)), atol=1e-12)
    cross = np.cross((fwd - cam)[..., None, :], out[..., :5, :] - cam)  # still on each ray
    np.testing.assert_allclose(cross, 0.0, atol=1e-12)
    np.testing.assert_allclose(out[..., 5, :], fwd, atol=1e-12)


def test_config_defaults_and_bounds() -> None:
    cfg = SubjectModel.Config()
    assert cfg.heel_knee_cost == 1.0 and cfg.foot_plane_drift
    SubjectModel.Config(heel_knee_cost=0, foot_plane_drift=False)  # version 1.10
    for bad in ({"heel_knee_cost": -1}, {"heel_knee_cost": 11}):
        with pytest.raises(ValueError):
            SubjectModel.Config(**bad)
