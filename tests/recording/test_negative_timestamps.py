"""Recordings whose clock is below zero, each reader as its clock allows (all were stored as read):

* a frame directory's ``timestamps.csv`` is the user's clock (times relative to a sync or trigger
  event, a 32-bit tick counter written signed): shifted so the first frame is at 0, the shift in
  ``recording/details.timestamp_shift_us`` and named by ``kinegait import``;
* ROS time is never negative (ROS 1's is unsigned, rclcpp refuses it): a header stamp below zero
  (or a nanosec of a second or more) is refused naming the bag, topic and message;
* Azure Kinect device timestamps are unsigned: a negative ``K4A_START_OFFSET_NS``, or a pts that
  takes a frame below zero, is refused naming the file.
A trial store keeps the times it has (an import is a copy)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import typer
from kinegait.stages.commands.recording import import_recording, register
from kinegait.stages.common.recording import RecordingError
from kinegait.stages.source.azure_mkv import AzureMkvReader, write_azure_mkv
from kinegait.stages.source.frame_dir import FrameDirReader, write_frame_dir
from kinegait.stages.source.rosbag import write_kinect2_bag
from typer.testing import CliRunner

from kinegait.store import TrialStore
from kinegait.trial import TrialInfo

# cx, cy, fx, fy, k1..k6, codx, cody, p2, p1 (normalised), as tests/recording/test_azure_mkv.py
PARAMS = [0.5, 0.49, 0.49, 0.4925, 0.1, -0.2, 0.03, 0.0, 0.0, 0.0, 0.0, 0.0, -0.0005, 0.0002]
CALIB = {"CalibrationInformation": {"Cameras": [{"Purpose": "CALIBRATION_CameraPurposeDepth", "Intrinsics": {
    "ModelType": "CALIBRATION_LensDistortionModelBrownConrady", "ModelParameters": PARAMS}}]}}


def _frames(n: int, h: int = 424, w: int = 512) -> np.ndarray:
    return np.full((n, h, w), 100, np.uint16)


def test_frame_dir_clock_below_zero_is_shifted_to_start_at_zero_and_said(tmp_path: Path) -> None:
    ts = np.array([-100_000, -66_667, -33_333, 0, 33_334], np.int64)
    d = write_frame_dir(tmp_path / "rec", _frames(5), _frames(5), ts)
    r = FrameDirReader(d)
    assert r.meta.details["timestamp_shift_us"] == 100_000
    assert "timestamps.csv starts at -100000 us" in r.meta.details["timestamps"]
    app = typer.Typer()
    register(app)
    app.command("noop")(lambda: None)
    res = CliRunner().invoke(app, ["import", str(d), str(tmp_path / "t.zarr")])
    assert res.exit_code == 0, res.output
    assert "timestamps shifted by +100000 us: the recording's clock starts below zero" in res.output
    st = TrialStore.open(tmp_path / "t.zarr")
    np.testing.assert_array_equal(st.read_frames().timestamp_us, ts + 100_000)  # the steps kept
    assert st.group("recording").attrs["details"]["timestamp_shift_us"] == 100_000
    assert st.group("recording").attrs["n_dropped"] == 0


def test_frame_dir_clock_whose_shift_overflows_is_refused_naming_the_file(tmp_path: Path) -> None:
    """The reviewer: -2**63 and 2**63 - 1 (each within range) shifted past int64: a bare OverflowError."""
    d = write_frame_dir(tmp_path / "rec", _frames(2), _frames(2), np.array([0, 1], np.int64))
    (d / "timestamps.csv").write_text(f"frame,timestamp_us\n0,{-(2**63)}\n1,{2**63 - 1}\n")
    with pytest.raises(RecordingError, match=r"timestamps\.csv: the timestamps run from -9223372036854775808 to "
                                             r"9223372036854775807 us \(frames 0 and 1\), a span longer"):
        import_recording(d, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def test_frame_dir_clock_at_or_above_zero_is_kept(tmp_path: Path) -> None:
    ts = np.array([0, 33_333, 66_667], np.int64) + 5_000_000
    d = write_frame_dir(tmp_path / "rec", _frames(3), _frames(3), ts)
    import_recording(d, tmp_path / "t.zarr")
    st = TrialStore.open(tmp_path / "t.zarr")
    np.testing.assert_array_equal(st.read_frames().timestamp_us, ts)
    assert "timestamp_shift_us" not in st.group("recording").attrs["details"]


def test_ros_header_stamp_below_zero_is_refused(tmp_path: Path) -> None:
    """ROS 2's Time has a signed sec; ROS 1's is unsigned (a bag cannot hold one)."""
    ts = np.arange(4, dtype=np.int64) * 33_333 - 50_000  # message 0 at -0.05 s, message 1 at -0.016667 s
    bag = write_kinect2_bag(tmp_path / "r2", _frames(4), _frames(4), ts, ros=2)
    with pytest.raises(RecordingError, match=r"r2: /kinect2/sd/image_(ir|depth) message 0: header stamp -1 s "
                                             r"950000000 ns is not a ROS time \(expected sec >= 0"):
        import_recording(bag, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()
    good = write_kinect2_bag(tmp_path / "g2", _frames(4), _frames(4), ts + 50_000, ros=2)
    import_recording(good, tmp_path / "g.zarr")  # a clock from 0 reads
    assert TrialStore.open(tmp_path / "g.zarr").n_frames == 4


def test_azure_start_offset_below_zero_is_refused(tmp_path: Path) -> None:
    ir = _frames(3, 288, 320)
    ts = np.arange(3, dtype=np.int64) * 33_000
    mkv = write_azure_mkv(tmp_path / "r.mkv", ir, ir.copy(), ts, calibration=CALIB, depth_mode="NFOV_2X2BINNED",
                          start_offset_ns=-5_000_000_000)
    with pytest.raises(RecordingError, match=r"r\.mkv: tag K4A_START_OFFSET_NS is -5000000000, expected a device "
                                             r"timestamp >= 0 ns"):
        import_recording(mkv, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def test_azure_pts_taking_a_frame_below_zero_is_refused(tmp_path: Path) -> None:
    """FFmpeg's demuxer gives no negative pts for the files PyAV writes, so the packets are replaced."""
    ir = _frames(3, 288, 320)
    ts = np.arange(3, dtype=np.int64) * 33_000
    mkv = write_azure_mkv(tmp_path / "r.mkv", ir, ir.copy(), ts, calibration=CALIB, depth_mode="NFOV_2X2BINNED",
                          start_offset_ns=1_000_000_000)

    class Remuxed(AzureMkvReader):  # pts 2 s earlier, as a remuxer that shifted them below zero
        def _packets(self) -> Iterator[tuple[str, int, np.ndarray]]:
            for title, us, img in super()._packets():
                yield title, us - 2_000_000, img

    with pytest.raises(RecordingError, match=r"r\.mkv: frame 0 \(pts -2000000 us\): device time -1000000 us with "
                                             r"K4A_START_OFFSET_NS 1000000000, expected >= 0"):
        list(Remuxed(mkv).frames())
    with AzureMkvReader(mkv) as r:
        assert [f.timestamp_us for f in r.frames()] == [1_000_000, 1_033_000, 1_066_000]


def test_trial_store_keeps_its_times_below_zero(tmp_path: Path) -> None:
    ts = np.array([-66_666, -33_333, 0], np.int64)
    with TrialStore.create(tmp_path / "s.zarr", TrialInfo(trial_id="s", width=8, height=6)) as s:
        s.frames_writer(6, 8).append(_frames(3, 6, 8), _frames(3, 6, 8), ts)
    import_recording(tmp_path / "s.zarr", tmp_path / "copy.zarr")
    np.testing.assert_array_equal(TrialStore.open(tmp_path / "copy.zarr").read_frames().timestamp_us, ts)
