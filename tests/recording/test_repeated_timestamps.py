"""Two frames at one timestamp are refused where the frames are read, naming the store and frame. A
trial store with a repeated timestamp was imported ("45 frames, 1 dropped") and run: clean, detect
and identify ran before the events stage refused it ("timestamps must increase strictly; frame 5 has
t=0.133 s after 0.133 s"), naming no store."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.commands.recording import import_recording
from kinegait.stages.common.recording import RawFrame, RecordingError, write_recording
from kinegait.stages.source.recording import TrialStoreReader

from kinegait.store import StoreError, TrialStore
from kinegait.trial import TrialInfo


def _store(path: Path, ts: list[int]) -> Path:
    n = len(ts)
    with TrialStore.create(path, TrialInfo(trial_id=path.stem, width=8, height=6)) as s:
        s.frames_writer(6, 8).append(np.ones((n, 6, 8), np.uint16), np.ones((n, 6, 8), np.uint16),
                                     np.asarray(ts, np.int64))
    return path


@pytest.mark.parametrize("ts2", [33333, 20000])
def test_store_with_repeated_or_backwards_timestamp_is_refused_when_read(tmp_path: Path, ts2: int) -> None:
    st = _store(tmp_path / "t.zarr", [0, 33333, ts2, 99999])
    with pytest.raises(StoreError, match=rf"t\.zarr/frames/timestamp_us: frame 2 at {ts2} us is not after frame 1 "
                                         r"\(33333 us\), expected increasing timestamps"):
        TrialStore.open(st).read_frames()
    assert TrialStore.open(_store(tmp_path / "ok.zarr", [0, 33333, 66666, 99999])).read_frames().timestamp_us[2] == 66666


def test_import_of_a_recording_with_a_repeated_timestamp_is_refused(tmp_path: Path) -> None:
    """The sink under every reader: it refused a timestamp earlier than the previous one, not the same one."""
    st = _store(tmp_path / "t.zarr", [0, 33333, 66666, 99999])

    class Repeating(TrialStoreReader):  # frame 2 at frame 1's time, as a recording with a repeated stamp
        def frames(self) -> Iterator[RawFrame]:
            for fr in super().frames():
                yield fr if fr.number != 2 else replace(fr, timestamp_us=33333)

    out = tmp_path / "out.zarr"
    with pytest.raises(RecordingError, match=r"t\.zarr: frame 2: timestamp 33333 us is the same as the previous "
                                             r"frame's 33333 us \(expected increasing timestamps\)"):
        with TrialStore.create(out, TrialInfo(trial_id="out")) as s:
            write_recording(Repeating(st), s)
    assert not out.exists()
    import_recording(st, tmp_path / "good.zarr")  # the store as it is imports
    assert TrialStore.open(tmp_path / "good.zarr").n_frames == 4


@pytest.mark.parametrize("ros", [1, 2])
def test_ros_bag_with_a_repeated_header_stamp_names_the_message(tmp_path: Path, ros: int) -> None:
    """A repeated or earlier stamp on one topic paired with another frame's image, and the frames after it
    were dropped as 'two pairs mapped to one frame slot': 12 frames read as 8 with '3 dropped'."""
    from kinegait.stages.source.rosbag import write_kinect2_bag

    ir = np.full((6, 424, 512), 100, np.uint16)
    ts = np.arange(6, dtype=np.int64) * 33333 + 10**6
    ts[4] = ts[3]
    bag = write_kinect2_bag(tmp_path / ("r.bag" if ros == 1 else "r2"), ir, ir.copy(), ts, ros=ros)
    with pytest.raises(RecordingError, match=r"/kinect2/sd/image_(ir|depth) message 4: header stamp 1099999000 ns is "
                                             r"the same as the previous message's 1099999000 ns"):
        import_recording(bag, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def test_azure_mkv_with_two_frames_at_one_time_names_the_frame(tmp_path: Path) -> None:
    """The second frame of a track at one time replaced the first before pairing: frame 4's IR was
    stored with frame 5's depth ('5 frames, 1 dropped')."""
    from kinegait.stages.source.azure_mkv import write_azure_mkv

    # cx, cy, fx, fy, k1..k6, codx, cody, p2, p1 (normalised), as tests/recording/test_azure_mkv.py
    params = [0.5, 0.49, 0.49, 0.4925, 0.1, -0.2, 0.03, 0.0, 0.0, 0.0, 0.0, 0.0, -0.0005, 0.0002]
    calib = {"CalibrationInformation": {"Cameras": [{"Purpose": "CALIBRATION_CameraPurposeDepth", "Intrinsics": {
        "ModelType": "CALIBRATION_LensDistortionModelBrownConrady", "ModelParameters": params}}]}}
    ir = np.full((6, 288, 320), 100, np.uint16)
    ts = np.arange(6, dtype=np.int64) * 33_000
    ts[5] = ts[4]
    mkv = write_azure_mkv(tmp_path / "r.mkv", ir, ir.copy(), ts, calibration=calib, depth_mode="NFOV_2X2BINNED")
    with pytest.raises(RecordingError, match=r"r\.mkv: (DEPTH|IR) frame 5 \(pts 132\): at 132000 us, the same time as "
                                             r"the track's previous frame \(132000 us\)"):
        import_recording(mkv, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def test_ros_bag_pairs_in_one_frame_slot_are_counted_and_reported(tmp_path: Path) -> None:
    """The bad-input review: a pair whose stamps fell in an earlier pair's frame slot (jitter) was
    skipped ('keep the first') and counted nowhere."""
    import typer
    from kinegait.stages.commands.recording import register
    from kinegait.stages.source.rosbag import write_kinect2_bag
    from typer.testing import CliRunner

    ir = np.full((6, 424, 512), 100, np.uint16)
    ts = np.arange(6, dtype=np.int64) * 33333 + 10**6
    ts[3] = ts[2] + 5000  # 5 ms after frame 2: the same 30 Hz slot (ROS 2: no header seq to number frames)
    bag = write_kinect2_bag(tmp_path / "r2", ir, ir.copy(), ts, ros=2)
    app = typer.Typer()
    register(app)
    app.command("noop")(lambda: None)
    r = CliRunner().invoke(app, ["import", str(bag), str(tmp_path / "t.zarr")])
    assert r.exit_code == 0, r.output
    assert "1 IR/depth pair(s) skipped" in r.output, r.output
    st = TrialStore.open(tmp_path / "t.zarr")
    assert st.n_frames == 5 and st.group("recording").attrs["same_slot_pairs"] == 1
    # the pipeline's own import (the recording source, as paper.yaml uses it) records it too
    from kinegait.stages.source.recording import RecordingSource

    from kinegait.stage import StageContext
    from kinegait.trial import TrialInfo

    with TrialStore.create(tmp_path / "p.zarr", TrialInfo(trial_id="p")) as store:
        RecordingSource({}).materialize(StageContext(trial=store.info), str(bag), store)
    assert TrialStore.open(tmp_path / "p.zarr").group("recording").attrs["same_slot_pairs"] == 1
