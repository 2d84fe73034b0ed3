"""report-folder's C3D and TRC read back (mocap source) as the analysis that wrote them.

Image pipelines have their trajectories in the camera frame (X right, Y down, Z depth, origin
at the camera). Report-folder 4 wrote the C3D in that frame without naming its axes; the mocap
reader guessed +Y up (the markers' median Y is positive below the camera) and read the knee
angle upside down (QA: peak flexion -2.8 / 10.1 deg, SI 353.9 % against 60.7 / 61.3). The C3D is
now X walking, Z up with POINT:X_SCREEN / Y_SCREEN, and the reader takes Y_SCREEN as vertical.
The TRC is on the C3D's frame grid (dropped frames are rows of empty fields).
"""

from __future__ import annotations

import ezc3d
import numpy as np
import pytest
from kinegait.stages.analyze.gait_analysis import GaitAnalysis
from kinegait.stages.common.mocap_io import load_motion
from kinegait.stages.common.walker import to_camera, walker_markers
from kinegait.stages.dispatch.report_folder import ReportFolder
from kinegait.stages.fill.linear import LinearFill
from kinegait.stages.source.mocap import MocapSource

from kinegait.artifacts import Markers
from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.trial import TrialInfo

DROPPED = [18, 19, 68, 101]  # of 150 frames at 30 Hz


def _camera_trial(direction: int) -> Markers:
    """A 5 s walker trial seen by a camera on the subject's right, with 4 dropped frames."""
    full, _ = walker_markers(5.0, rate_hz=30.0)
    keep = np.setdiff1d(np.arange(full.time_s.size), DROPPED)
    pos = to_camera(full.position_m, direction=direction)[keep]
    return Markers(labels=list(full.labels), time_s=full.time_s[keep], position_m=pos,
                   centroid_px=full.centroid_px[keep], confidence=full.confidence[keep], filled=full.filled[keep],
                   valid=full.valid[keep], frame="camera", vertical_axis="-Y",
                   progression_axis="+X" if direction > 0 else "-X")


def _read_back(tmp, src) -> dict:
    """The gait report of the mocap source's reading of ``src`` (gaps filled linearly)."""
    info = TrialInfo(trial_id=src.stem)
    ctx = StageContext(trial=info, out_dir=tmp)
    path = tmp / f"{src.parent.name}-{src.suffix[1:]}.zarr"
    with TrialStore.create(path, info) as st:
        MocapSource().materialize(ctx, str(src), st)
    m = MocapSource().load(TrialStore.open(path))["markers"]
    m = LinearFill().run(ctx, markers=m)["markers"]
    return GaitAnalysis().run(ctx, markers=m)["gait"].report


def _side_mean(rep: dict, key: str, side: str) -> float:
    return float(rep["summary"]["per_side"][key][side]["mean"])


def _assert_same_gait(got: dict, want: dict) -> None:
    for side in "LR":
        assert _side_mean(got, "knee_peak_flexion_deg", side) == pytest.approx(
            _side_mean(want, "knee_peak_flexion_deg", side), abs=0.5)
        for key in ("step_length_m", "stride_length_m"):
            assert _side_mean(got, key, side) == pytest.approx(_side_mean(want, key, side), abs=0.005)
    assert got["summary"]["symmetry_index_pct"]["knee_peak_flexion_deg"] == pytest.approx(
        want["summary"]["symmetry_index_pct"]["knee_peak_flexion_deg"], abs=1.0)
    assert len(got["events"]) == len(want["events"])
    for e in want["events"]:
        t = [g["time_s"] for g in got["events"] if (g["side"], g["kind"]) == (e["side"], e["kind"])]
        assert t and min(abs(np.asarray(t) - e["time_s"])) < 0.005, e


@pytest.fixture(scope="module", params=[1, -1], ids=["walking+X", "walking-X"])
def exported(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("frames")
    m = _camera_trial(request.param)
    ctx = StageContext(trial=TrialInfo(trial_id="cam", frame_rate_hz=30.0), out_dir=tmp)
    gait = GaitAnalysis().run(ctx, markers=m)["gait"]
    ReportFolder().run(ctx, gait=gait, markers=m)
    return tmp / "cam", gait.report


def test_camera_frame_trial_is_plausible(exported) -> None:
    _folder, rep = exported
    assert all(40.0 < _side_mean(rep, "knee_peak_flexion_deg", s) < 80.0 for s in "LR")


@pytest.mark.parametrize("name", ["trajectories.c3d", "trajectories.trc"])
def test_round_trip_keeps_knee_events_and_lengths(exported, tmp_path, name) -> None:
    folder, want = exported
    _assert_same_gait(_read_back(tmp_path, folder / name), want)


def test_c3d_is_z_up_and_names_its_axes(exported) -> None:
    folder, _rep = exported
    c = ezc3d.c3d(str(folder / "trajectories.c3d"))
    point = c["parameters"]["POINT"]
    assert point["X_SCREEN"]["value"] == ["+X"] and point["Y_SCREEN"]["value"] == ["+Z"]
    motion = load_motion(folder / "trajectories.c3d")
    assert motion.vertical_axis == "+Z" and motion.progression_axis == "+X"
    sho, hee = motion.marker("R_SHO"), motion.marker("R_HEE")
    assert np.nanmedian(sho[:, 2] - hee[:, 2]) > 1.0  # the shoulder is ~1.3 m above the heel
    assert np.nanmean(np.diff(hee[:, 0])) > 0  # walking along +X


def test_trc_and_c3d_have_the_same_frames(exported) -> None:
    folder, _rep = exported
    c3d, trc = load_motion(folder / "trajectories.c3d"), load_motion(folder / "trajectories.trc")
    assert c3d.n_frames == trc.n_frames == 150 and c3d.rate_hz == trc.rate_hz == 30.0
    lines = (folder / "trajectories.trc").read_text().splitlines()
    assert lines[2].split("\t")[2] == "150"  # NumFrames
    rows = [r.split("\t") for r in lines[5:]]
    assert len(rows) == 150
    np.testing.assert_allclose([float(r[1]) for r in rows], np.arange(150) / 30.0, atol=1e-5)
    for f in DROPPED:  # a dropped frame: its number and time, every marker field empty
        assert rows[f][0] == str(f + 1) and all(x == "" for x in rows[f][2:])
    assert np.isnan(c3d.positions_m[DROPPED]).all() and np.isnan(trc.positions_m[DROPPED]).all()
    seen = np.isfinite(c3d.positions_m[..., 0])
    np.testing.assert_array_equal(seen, np.isfinite(trc.positions_m[..., 0]))
    # the same points: TRC (X walking, Y up, Z right) vs C3D (X walking, Y left, Z up)
    np.testing.assert_allclose(trc.positions_m[seen][:, [0, 1, 2]], c3d.positions_m[seen][:, [0, 2, 1]] * [1, 1, -1],
                               atol=2e-6)


def test_native_c3d_frame_reads_back_through_its_screen_axes(tmp_path) -> None:
    m = _camera_trial(1)
    ctx = StageContext(trial=TrialInfo(trial_id="nat", frame_rate_hz=30.0), out_dir=tmp_path)
    gait = GaitAnalysis().run(ctx, markers=m)["gait"]
    ReportFolder(ReportFolder.Config(c3d_frame="native", export_trc=False)).run(ctx, gait=gait, markers=m)
    f = tmp_path / "nat" / "trajectories.c3d"
    assert ezc3d.c3d(str(f))["parameters"]["POINT"]["Y_SCREEN"]["value"] == ["-Y"]
    assert load_motion(f).vertical_axis == "-Y"
    _assert_same_gait(_read_back(tmp_path, f), gait.report)
