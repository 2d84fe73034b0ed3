"""The walkway ROI model and the walkway-roi clean stage."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.clean.walkway_roi import WalkwayRoi
from kinegait.stages.common.camera import border_rays, pixel_to_camera
from kinegait.stages.common.synthetic_markers import WalkerSpec, synth_trial
from kinegait.stages.common.walkway import (
    fit_plane,
    ransac_plane,
    roi_contains,
    scene_params,
    to_floor_coords,
    view_wedge_half_angle_deg,
)

from kinegait.artifacts import Frames
from kinegait.stage import StageContext
from kinegait.testing import StageContractTests
from kinegait.trial import Intrinsics, SceneCalibration, TrialInfo

CORNERS = np.array([[-1.4, 0.85, 1.9], [1.4, 0.85, 1.9], [1.4, 0.85, 3.1], [-1.4, 0.85, 3.1]])


def _params() -> dict:
    return scene_params(CORNERS, beta_deg=70.0, lateral_margin_m=0.3, height_min_m=-0.05, height_max_m=2.2,
                        z_min_m=0.5, z_max_m=4.5)


def test_scene_params_geometry() -> None:
    p = _params()
    assert np.allclose(p["normal"], [0, -1, 0])
    assert p["L_m"] == pytest.approx(np.linalg.norm([0, 0.85, 2.5]))
    half = p["L_m"] * np.tan(np.radians(35))
    assert p["s_max_m"] == pytest.approx(half) and np.allclose(p["end_point_m"], [half, 0.85, 2.5])
    sw = to_floor_coords(p, np.array([[0.0, 0.85 - 1.0, 2.5]]))
    assert np.allclose(sw, [[0.0, 0.0, 1.0]])


def test_roi_contains_subject_not_clutter() -> None:
    p = _params()
    pts = np.array([
        [0.0, 0.0, 2.4],    # subject's hip height on the walkway: inside
        [0.5, 0.8, 2.6],    # foot on the floor: inside
        [0.0, 0.0, 4.1],    # back wall: outside (lateral)
        [0.0, 0.0, 0.45],   # too near: outside
        [0.0, -1.6, 2.5],   # 2.45 m above the floor: outside
        [2.5, 0.0, 2.5],    # beyond the end point / view wedge: outside
        [np.nan, 0, 2.5],   # unknown: outside
    ])
    assert roi_contains(p, pts).tolist() == [True, True, False, False, False, False, False]


def test_plane_fits() -> None:
    rng = np.random.default_rng(0)
    floor = np.column_stack([rng.uniform(-2, 2, 600), np.full(600, 0.9), rng.uniform(1, 4, 600)])
    floor[:, 1] += rng.normal(0, 0.003, 600)
    clutter = rng.uniform([-2, -1, 1], [2, 0.8, 4], (300, 3))
    n, d, inl = ransac_plane(np.vstack([floor, clutter]))
    assert np.allclose(n, [0, -1, 0], atol=0.01) and d == pytest.approx(0.9, abs=0.005)
    assert inl[:600].mean() > 0.95 and inl[600:].mean() < 0.1
    with pytest.raises(ValueError, match="collinear"):
        fit_plane(np.array([[0, 0, 1.0], [1, 0, 1], [2, 0, 1]]))
    with pytest.raises(ValueError, match="4 finite"):
        scene_params(CORNERS[:3], beta_deg=70, lateral_margin_m=0, height_min_m=0, height_max_m=2, z_min_m=0.5,
                     z_max_m=4.5)


#: Kinect v2 factory-like intrinsics (the simulator's, 512 x 424 depth image), with their lens distortion
KINECT = Intrinsics(fx=365.456, fy=365.456, cx=254.878, cy=205.395, k1=0.0905474, k2=-0.26819, k3=0.0950862)


def test_view_wedge_pinhole_level_camera() -> None:
    """A level pinhole camera: the wedge's half-angle is atan of the wider side's half-width / fx."""
    k = Intrinsics(fx=365.5, fy=365.5, cx=250.0, cy=212.0)
    half = view_wedge_half_angle_deg(_params(), border_rays(k, 512, 424))
    assert half == pytest.approx(np.degrees(np.arctan((512 - 250.0) / 365.5)), abs=1e-6)  # libfreenect2 +0.5 px


@pytest.mark.parametrize("pitch_deg", [0.0, 12.0])
def test_view_wedge_holds_every_border_pixel(pitch_deg: float) -> None:
    """Points seen at the image's first and last columns (any row, any depth) pass the wedge test with
    the sensor's wedge; with beta / 2 (version 1.0) the distortion-widened outer columns fall outside."""
    c, s_ = np.cos(np.radians(pitch_deg)), np.sin(np.radians(pitch_deg))
    rot = np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])  # camera pitched down: the floor rotates up in view
    corners = CORNERS @ rot.T
    sensor = scene_params(corners, beta_deg=70.0, lateral_margin_m=10, height_min_m=-10, height_max_m=10,
                          z_min_m=0.01, z_max_m=50)
    beta = dict(sensor)
    sensor["wedge_half_angle_deg"] = view_wedge_half_angle_deg(sensor, border_rays(KINECT, 512, 424))
    sensor["s_min_m"], sensor["s_max_m"] = -1e3, 1e3  # the wedge alone: not the start / end points
    beta["s_min_m"], beta["s_max_m"] = -1e3, 1e3
    v = np.arange(40, 390, 10.0)
    for u in (0.0, 511.0):
        pts = pixel_to_camera(np.full_like(v, u), v, np.full_like(v, 2.4), KINECT)
        assert roi_contains(sensor, pts).all()
        assert not roi_contains(beta, pts[v > 300]).all()
    assert sensor["wedge_half_angle_deg"] > 35.5
    if pitch_deg:
        return  # a pitched camera's edges are not straight lines on the floor: its wedge holds its corners
    assert sensor["wedge_half_angle_deg"] < 38.0
    # a level camera: points beyond the image stay outside
    far = pixel_to_camera(np.array([560.0, -50.0]), np.array([205.0, 205.0]), np.array([2.4, 2.4]), KINECT)
    assert not roi_contains(sensor, far).any()


@pytest.fixture(scope="module")
def trial():
    return synth_trial(WalkerSpec(n_frames=20, seed=1))


def _run(trial, corners=None):
    frames = Frames(ir=trial.ir, depth=trial.depth, timestamp_us=trial.timestamp_us)
    info = TrialInfo(trial_id="t", scene=SceneCalibration(floor_corners_camera_m=corners))
    return WalkwayRoi().run(StageContext(trial=info), frames=frames)["scene"]


def test_stage_given_corners_and_ransac_agree(trial) -> None:
    given = _run(trial, trial.floor_corners_m.tolist())
    auto = _run(trial)
    assert given.params["corners_source"] == "calibration" and auto.params["corners_source"] == "ransac"
    assert np.allclose(auto.floor_normal, given.floor_normal, atol=0.01)
    assert auto.floor_offset_m == pytest.approx(given.floor_offset_m, abs=0.01)
    truth = trial.truth
    vis = truth["visibility"] == 0
    for scene in (given, auto):
        inside = roi_contains(scene.params, truth["marker_position_m"])
        assert inside[vis].mean() == 1.0, "every visible marker lies inside the ROI"
        assert not roi_contains(scene.params, truth["distractor_position_m"]).any(), "distractors lie outside"


def test_stage_wedge_sensor_or_beta(trial) -> None:
    """The stage records its wedge: the sensor's view edges by default, beta / 2 on request."""
    frames = Frames(ir=trial.ir, depth=trial.depth, timestamp_us=trial.timestamp_us)
    info = TrialInfo(trial_id="t", scene=SceneCalibration(floor_corners_camera_m=trial.floor_corners_m.tolist()))
    ctx = StageContext(trial=info)
    sensor = WalkwayRoi().run(ctx, frames=frames)["scene"].params
    beta = WalkwayRoi({"wedge": "beta"}).run(ctx, frames=frames)["scene"].params
    assert beta["wedge_half_angle_deg"] == pytest.approx(35.0)
    assert 35.0 < sensor["wedge_half_angle_deg"] < 40.0
    assert sensor["s_max_m"] == beta["s_max_m"], "the start / end points stay at -/+ L tan(beta / 2)"


def test_stage_bad_corners(trial) -> None:
    with pytest.raises(ValueError, match="4 x 3"):
        _run(trial, [[0, 0, 1], [1, 0, 1]])


class TestWalkwayRoiContract(StageContractTests):
    stage_class = WalkwayRoi
