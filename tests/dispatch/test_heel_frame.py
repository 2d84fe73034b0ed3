"""The report's heel figure: which frame its values are in, and the labels that say so.

QA: the lower panel said "up (m)" while image pipelines plotted the camera's -Y coordinate,
origin at the camera (about -0.9 m at the floor for a camera at hip height). With the clean
stage's floor plane (report-folder's ``scene`` input, wired in pipelines/paper.yaml) the figure
now plots the height above the floor and the position along the floor; without it, the axes
name the trajectories' own frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.analyze.gait_analysis import GaitAnalysis
from kinegait.stages.common.walker import to_camera, walker_markers
from kinegait.stages.dispatch.report_folder import FLOOR_LABELS, heel_figure

from kinegait.artifacts import Markers, Scene
from kinegait.stage import StageContext
from kinegait.trial import TrialInfo

REPO = Path(__file__).resolve().parents[2]
CAMERA_HEIGHT_M = 0.9


def _plotted(rf) -> dict[str, tuple[np.ndarray, np.ndarray]]:  # type: ignore[no-untyped-def]
    """The heel lines of the figure: colour -> (forward values, up values) as drawn."""
    out = {}
    for side, colour in (("L", "#c0392b"), ("R", "#27ae60")):
        fw = [ln for ln in rf.axes[0].lines if ln.get_color() == colour and ln.get_linestyle() == "-"]
        up = [ln for ln in rf.axes[1].lines if ln.get_color() == colour and ln.get_linestyle() == "-"]
        assert len(fw) == len(up) == 1, side
        out[side] = (np.asarray(fw[0].get_ydata(), float), np.asarray(up[0].get_ydata(), float))
    return out


def _tilted_camera_trial(pitch_deg: float, direction: int = 1) -> tuple[Markers, Scene, np.ndarray]:
    """A walker seen by a camera at 0.9 m on the subject's right, pitched down by ``pitch_deg``;
    its floor plane (as the clean stage states it) and the lab positions (Z up from the floor)."""
    lab, _ = walker_markers(4.0, rate_hz=30.0, seed=1)
    level = to_camera(lab.position_m, camera_height_m=CAMERA_HEIGHT_M, direction=direction)
    a = np.radians(pitch_deg)
    # about the camera's X axis: looking down, the floor ahead rises in the image (-Y)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    cam = level @ rot.T
    n = rot @ np.array([0.0, -1.0, 0.0])  # the floor's up normal; the floor is Y = 0.9 m in the level frame
    m = Markers(labels=list(lab.labels), time_s=lab.time_s, position_m=cam, centroid_px=lab.centroid_px,
                confidence=lab.confidence, filled=lab.filled, valid=lab.valid, frame="camera", vertical_axis="-Y",
                progression_axis="+X" if direction > 0 else "-X")
    corners = np.array([[-1.0, CAMERA_HEIGHT_M, 2.0], [1.0, CAMERA_HEIGHT_M, 2.0], [1.0, CAMERA_HEIGHT_M, 4.0],
                        [-1.0, CAMERA_HEIGHT_M, 4.0]]) @ rot.T
    scene = Scene(floor_corners_m=corners, floor_normal=n.tolist(), floor_offset_m=CAMERA_HEIGHT_M)
    return m, scene, np.asarray(lab.position_m)


@pytest.mark.parametrize("pitch_deg, direction", [(0.0, 1), (12.0, 1), (12.0, -1)])
def test_heel_heights_above_the_floor_with_the_scene(pitch_deg: float, direction: int) -> None:
    m, scene, lab = _tilted_camera_trial(pitch_deg, direction)
    report = GaitAnalysis().run(StageContext(trial=TrialInfo(trial_id="t")), markers=m)["gait"].report
    rf = heel_figure(report, m, scene=scene)
    assert rf is not None
    assert (rf.axes[0].get_ylabel(), rf.axes[1].get_ylabel()) == FLOOR_LABELS == (
        "forward along floor (m)", "height above floor (m)")
    lines = _plotted(rf)
    for side in "LR":
        j = m.labels.index(f"{side}_HEE")
        forward, up = lines[side]
        # the lab's Z is the height above its floor; the camera's foot point is at the walk's mean X
        np.testing.assert_allclose(up, lab[:, j, 2], atol=1e-9)
        np.testing.assert_allclose(forward, lab[:, j, 0] - np.nanmean(lab[:, :, 0]), atol=1e-9)
        assert 0.0 < np.nanmin(up) < 0.08  # the heel marker just above the floor, not ~ -0.9 m
    assert "above the floor plane" in rf.caption


def test_without_the_scene_the_axes_name_the_camera_frame() -> None:
    m, _scene, lab = _tilted_camera_trial(0.0)
    report = GaitAnalysis().run(StageContext(trial=TrialInfo(trial_id="t")), markers=m)["gait"].report
    rf = heel_figure(report, m)
    assert rf is not None
    assert (rf.axes[0].get_ylabel(), rf.axes[1].get_ylabel()) == ("forward: camera +X (m)", "up: camera -Y (m)")
    assert "camera frame, origin at the camera" in rf.caption
    up = _plotted(rf)["R"][1]
    np.testing.assert_allclose(up, lab[:, m.labels.index("R_HEE"), 2] - CAMERA_HEIGHT_M, atol=1e-9)
    assert np.nanmin(up) < -0.8  # what "up (m)" showed: the camera's height below zero
    # a lab (motion-capture) trial names the lab's axes
    lab_m, _ = walker_markers(4.0, rate_hz=30.0, seed=1)
    rf = heel_figure(report, lab_m)
    assert (rf.axes[0].get_ylabel(), rf.axes[1].get_ylabel()) == ("forward: lab +X (m)", "up: lab +Z (m)")


def test_a_camera_floor_cannot_be_applied_to_lab_markers() -> None:
    _m, scene, _lab = _tilted_camera_trial(0.0)
    lab_m, _ = walker_markers(4.0, rate_hz=30.0, seed=1)
    report = GaitAnalysis().run(StageContext(trial=TrialInfo(trial_id="t")), markers=lab_m)["gait"].report
    with pytest.raises(ValueError, match="'lab' frame"):
        heel_figure(report, lab_m, scene=scene)
    bad = scene.model_copy(update={"floor_normal": [0.0, -2.0, 0.0]})
    with pytest.raises(ValueError, match="floor_normal"):
        heel_figure(report, _m, scene=bad)


@pytest.mark.slow
def test_paper_pipeline_report_plots_heel_height_above_the_floor(tmp_path: Path) -> None:
    """A rendered simulated trial through pipelines/paper.yaml: the report's heel figure is in
    the clean stage's floor frame, its lowest heel within 3 cm of the truth's (a few cm)."""
    import zarr
    from kinegait.stages.commands.demo import write_synthetic_image_cohort

    from kinegait.cohort import TrialInput
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.spec import load_pipeline
    from kinegait.store import TrialStore

    (store,) = write_synthetic_image_cohort(tmp_path / "stores", 1, 1, duration_s=3.0, seed=2)
    pipe = load_pipeline(REPO / "pipelines" / "paper.yaml", sets=["report.with.figure_format=svg"])
    assert pipe.nodes["report"].inputs["scene"] == ("clean", "scene")
    res = run_pipeline(pipe, [TrialInput(str(store))], RunOptions(out_dir=tmp_path / "out"))
    assert not res.failures, res.failures
    page = (tmp_path / "out" / "S01_T01" / "report.html").read_text()
    assert "height above floor (m)" in page and "up (m)" not in page
    st = TrialStore.open(store)
    markers, scene = st.read_product("fill", "markers", Markers), st.read_product("clean", "scene", Scene)
    report = json.loads((tmp_path / "out" / "S01_T01" / "gait.json").read_text())
    lines = _plotted(heel_figure(report, markers, scene=scene))
    tg = zarr.open_group(str(store / "truth"), mode="r")
    truth = np.asarray(tg["marker_position_m"])
    labels = list(tg.attrs["labels"])
    # the simulated camera is level, its floor at camera Y = its height (the trial's floor calibration)
    floor_y = float(np.asarray(st.info.scene.floor_corners_camera_m)[0, 1])
    for side in "LR":
        truth_min = float(np.nanmin(floor_y - truth[:, labels.index(f"{side}_HEE"), 1]))
        got = float(np.nanmin(lines[side][1]))
        assert 0.0 < truth_min < 0.08 and abs(got - truth_min) < 0.03, (side, got, truth_min)
