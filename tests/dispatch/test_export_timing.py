"""Exported trajectories keep the samples' real times when frames were dropped.

C3D frames are uniform: report-folder writes each sample at the frame of its real time (dropped
frames are invalid points), so the EVENT times line up; the TRC has the same frames (a dropped
frame is a row of empty fields) and a TRC's Time column is read back by the mocap source. A round trip (report-folder -> mocap source) must reproduce positions frame for
frame and the events / cadence of the original.
"""

from __future__ import annotations

import ezc3d
import numpy as np
import pytest
from kinegait.stages.analyze.gait_analysis import GaitAnalysis
from kinegait.stages.common.exporters import to_opensim_frame, trc_text, write_c3d
from kinegait.stages.common.mocap_io import grid_frames, load_motion
from kinegait.stages.common.walker import walker_markers
from kinegait.stages.dispatch.report_folder import ReportFolder
from kinegait.stages.fill.linear import LinearFill
from kinegait.stages.source.mocap import MocapSource

from kinegait.artifacts import Markers
from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.trial import TrialInfo

DROPPED = [18, 19, 68, 101]  # frames the camera lost (of 150 at 30 Hz), away from the gait events


def _drop(m: Markers, frames: list[int]) -> Markers:
    keep = np.setdiff1d(np.arange(m.time_s.size), frames)
    return Markers(labels=list(m.labels), time_s=m.time_s[keep], position_m=m.position_m[keep],
                   centroid_px=m.centroid_px[keep], confidence=m.confidence[keep], filled=m.filled[keep],
                   valid=m.valid[keep], frame=m.frame, vertical_axis=m.vertical_axis,
                   progression_axis=m.progression_axis)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    full, _ = walker_markers(5.0, rate_hz=30.0)
    m = _drop(full, DROPPED)
    info = TrialInfo(trial_id="drop")
    ctx = StageContext(trial=info, out_dir=tmp)
    gait = GaitAnalysis().run(ctx, markers=m)["gait"]
    ReportFolder().run(ctx, gait=gait, markers=m)
    return tmp / "drop", full, m, gait.report["events"]


def _events_cadence(tmp, src) -> tuple[list[dict], float]:
    """Events and cadence of the mocap source's reading of ``src`` (gaps filled linearly)."""
    info = TrialInfo(trial_id=src.stem)
    ctx = StageContext(trial=info, out_dir=tmp)
    path = tmp / f"{src.stem}-{src.suffix[1:]}.zarr"
    with TrialStore.create(path, info) as st:
        MocapSource().materialize(ctx, str(src), st)
    m = MocapSource().load(TrialStore.open(path))["markers"]
    m = LinearFill().run(ctx, markers=m)["markers"]
    rep = GaitAnalysis().run(ctx, markers=m)["gait"].report
    return rep["events"], rep["summary"]["cadence_steps_per_min"]


def _assert_events_match(got: list[dict], want: list[dict], tol_s: float) -> None:
    assert len(got) == len(want)
    for e in want:
        t = [g["time_s"] for g in got if (g["side"], g["kind"]) == (e["side"], e["kind"])]
        assert min(abs(np.asarray(t) - e["time_s"])) < tol_s, e


def test_c3d_frames_follow_real_time(exported) -> None:
    folder, full, _m, events = exported
    c = ezc3d.c3d(str(folder / "trajectories.c3d"))
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(30.0)
    pts = c["data"]["points"]
    assert pts.shape[2] == full.time_s.size  # the dropped frames are present ...
    res = c["data"]["meta_points"]["residuals"][0]  # (marker, frame)
    assert (res[:, DROPPED] == -1).all() and (res[:, np.setdiff1d(np.arange(150), DROPPED)] >= 0).all()
    motion = load_motion(folder / "trajectories.c3d")
    assert np.isnan(motion.positions_m[DROPPED]).all()  # ... as invalid points
    keep = np.setdiff1d(np.arange(150), DROPPED)
    np.testing.assert_allclose(motion.positions_m[keep], full.position_m[keep], atol=1e-4)
    np.testing.assert_allclose(motion.time_s[keep], full.time_s[keep], atol=1e-9)
    np.testing.assert_allclose([e["time_s"] for e in motion.events], sorted(e["time_s"] for e in events), atol=1e-5)


def test_c3d_round_trip_keeps_events_and_cadence(exported, tmp_path) -> None:
    folder, _full, m, events = exported
    got, cadence = _events_cadence(tmp_path, folder / "trajectories.c3d")
    want = GaitAnalysis().run(StageContext(trial=TrialInfo(trial_id="x")), markers=m)["gait"].report
    _assert_events_match(got, events, 0.005)
    assert cadence == pytest.approx(want["summary"]["cadence_steps_per_min"], rel=0.005)


def test_trc_time_column_places_rows(exported, tmp_path) -> None:
    folder, full, m, events = exported
    keep = np.setdiff1d(np.arange(150), DROPPED)
    want = to_opensim_frame(full.position_m, full.vertical_axis, full.progression_axis)
    # report-folder writes the dropped frames as empty rows (the C3D's grid) ...
    motion = load_motion(folder / "trajectories.trc")
    assert motion.n_frames == full.time_s.size and "missing_frames" not in motion.meta
    assert np.isnan(motion.positions_m[DROPPED]).all()
    np.testing.assert_allclose(motion.positions_m[keep], want[keep], atol=1e-5)
    # ... and a TRC of another writer that leaves them out is placed by its Time column
    skipping = tmp_path / "skipping.trc"
    skipping.write_text(trc_text(list(m.labels), m.time_s, want[keep], 30.0, skipping.name))
    motion = load_motion(skipping)
    assert motion.n_frames == full.time_s.size and motion.meta["missing_frames"] == len(DROPPED)
    assert np.isnan(motion.positions_m[DROPPED]).all()
    np.testing.assert_allclose(motion.positions_m[keep], want[keep], atol=1e-5)
    got, cadence = _events_cadence(tmp_path, folder / "trajectories.trc")
    _assert_events_match(got, events, 0.005)
    want_rep = GaitAnalysis().run(StageContext(trial=TrialInfo(trial_id="x")), markers=m)["gait"].report
    assert cadence == pytest.approx(want_rep["summary"]["cadence_steps_per_min"], rel=0.005)


def test_trc_without_usable_time_column_is_read_in_order(tmp_path) -> None:
    full, _ = walker_markers(1.0, rate_hz=30.0)
    t = np.zeros(full.time_s.size)  # a Time column of zeros: rows in file order, as before
    f = tmp_path / "zeros.trc"
    f.write_text(trc_text(list(full.labels), t, full.position_m, 30.0, f.name))
    motion = load_motion(f)
    assert motion.n_frames == full.time_s.size and "time_column" in motion.meta


def test_grid_frames_jitter_and_off_rate() -> None:
    rng = np.random.default_rng(1)
    frames = np.setdiff1d(np.arange(3000), [5, 6, 700, 2999 - 10])  # 100 s at 30 Hz
    t = frames / 30.0 + rng.uniform(-0.004, 0.004, frames.size) + 12.0
    f, rate = grid_frames(t, 30.0)
    np.testing.assert_array_equal(f, frames - frames[0])
    assert rate == 30.0
    # a median of jittered intervals 0.15 % off drifts by 4.5 frames over 100 s: refined
    f, rate = grid_frames(t, 29.955)
    np.testing.assert_array_equal(f, frames - frames[0])
    assert rate == pytest.approx(30.0, rel=1e-4)


def test_write_c3d_keeps_nearest_of_two_samples_in_one_frame(tmp_path) -> None:
    t = np.array([0.0, 0.1, 0.2, 0.229, 0.4])  # at 10 Hz 0.2 and 0.229 are both frame 2, frame 3 is empty
    pos = np.arange(5, dtype=float)[:, None, None] * np.ones((5, 1, 3)) + 1.0
    write_c3d(tmp_path / "x.c3d", ["A"], t, pos, [], 10.0)
    motion = load_motion(tmp_path / "x.c3d")
    np.testing.assert_allclose(motion.positions_m[:, 0, 0], [1.0, 2.0, 3.0, np.nan, 5.0])
