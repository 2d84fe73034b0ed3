"""Capture loop (device thread, bounded queue, drop detection, streaming writes), replay and live source."""

from __future__ import annotations

import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest
import typer
from kinegait.stages.commands.recording import register_record
from kinegait.stages.common.capture import CaptureError, DeviceFrame, FrameQueue, capture_to_store
from kinegait.stages.common.recording import RecordingMeta
from kinegait.stages.source.frame_dir import write_frame_dir
from kinegait.stages.source.kinect_live import (
    TICK_US,
    Freenect2Device,
    KinectLiveSource,
    depth_to_uint16,
    ir_to_uint16,
)
from kinegait.stages.source.recording import TrialStoreReader
from kinegait.stages.source.replay import ReplayDevice, ReplaySource
from typer.testing import CliRunner

from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.testing import StageContractTests
from kinegait.trial import TrialInfo


class TestReplayContract(StageContractTests):
    stage_class = ReplaySource


class TestKinectLiveContract(StageContractTests):
    stage_class = KinectLiveSource


class FakeDevice:
    """Delivers ``n`` small frames; sequence numbers in ``skip`` are never delivered (device drops)."""

    def __init__(self, n: int, skip: tuple[int, ...] = (), period_s: float = 0.0, fail_at: int | None = None) -> None:
        self.n, self.skip, self.period_s, self.fail_at = n, set(skip), period_s, fail_at
        self.seq = 0
        self.started = self.stopped = False
        self.thread_names: set[str] = set()

    def start(self) -> RecordingMeta:
        self.started = True
        return RecordingMeta(format="fake", path="fake://0", width=8, height=4, frame_rate_hz=30.0, mirrored=True)

    @property
    def exhausted(self) -> bool:
        return self.seq >= self.n

    def read(self, timeout_s: float) -> DeviceFrame | None:
        self.thread_names.add(threading.current_thread().name)
        while self.seq in self.skip:
            self.seq += 1
        if self.seq >= self.n:
            return None
        if self.fail_at is not None and self.seq == self.fail_at:
            raise OSError("USB transfer failed")
        if self.period_s:
            time.sleep(self.period_s)
        s = self.seq
        self.seq += 1
        img = np.full((4, 8), s, np.uint16)
        return DeviceFrame(sequence=s, ir=img, depth=img + 1000, device_timestamp_us=s * 33_333)

    def stop(self) -> None:
        self.stopped = True


def new_store(tmp_path: Path, name: str = "c.zarr"):
    return TrialStore.create(tmp_path / name, TrialInfo(trial_id="c", width=8, height=4))


def test_frame_queue_drops_oldest() -> None:
    q = FrameQueue(3)
    for i in range(5):
        q.put(i)
    assert q.dropped == 2 and q.high_water == 3
    assert [q.get(0.01) for _ in range(3)] == [2, 3, 4]
    assert q.get(0.01) is None
    with pytest.raises(ValueError):
        FrameQueue(0)


def test_capture_streams_all_frames_in_chunks(tmp_path: Path) -> None:
    dev = FakeDevice(70)
    with new_store(tmp_path) as store:
        attrs = capture_to_store(dev, store, queue_size=200, block_frames=16)
    s = TrialStore.open(tmp_path / "c.zarr")
    f = s.read_frames(lazy=False)
    assert f.ir.shape == (70, 4, 8)
    np.testing.assert_array_equal(f.ir[:, 0, 0], np.arange(70))
    np.testing.assert_array_equal(f.timestamp_us, np.arange(70) * 33_333)
    assert s.root["frames"]["ir"].chunks[0] == 32  # core frame chunks
    host = s.root["recording"]["host_time_us"][...]
    assert host.shape == (70,) and np.all(np.diff(host) >= 0)
    assert attrs["n_dropped"] == 0 and attrs["stopped_by"] == "end of stream"
    assert s.info.mirrored is True and s.info.width == 8
    assert dev.started and dev.stopped
    assert dev.thread_names == {"kinegait-capture"}  # read only in the device thread


def test_device_drops_detected_from_sequence(tmp_path: Path) -> None:
    dev = FakeDevice(20, skip=(5, 6, 12))
    with new_store(tmp_path) as store:
        attrs = capture_to_store(dev, store)
    assert attrs["n_dropped_device"] == 3 and attrs["n_dropped_queue"] == 0
    assert attrs["dropped_ranges"] == [[5, 6], [12, 12]]
    s = TrialStore.open(tmp_path / "c.zarr")
    assert s.n_frames == 17


def test_slow_processing_overflows_queue_and_is_counted(tmp_path: Path) -> None:
    dev = FakeDevice(40, period_s=0.002)  # ~500 frames/s device
    seen: list[int] = []

    def slow(frame) -> None:
        seen.append(frame.number)
        time.sleep(0.02)  # 50 frames/s of processing cannot keep up

    with new_store(tmp_path) as store:
        attrs = capture_to_store(dev, store, queue_size=4, on_frame=slow)
    assert attrs["n_dropped_queue"] > 0
    assert attrs["n_dropped_device"] == 0
    s = TrialStore.open(tmp_path / "c.zarr")
    first = int(s.root["recording"]["frame_number"][0])
    # every queue loss is a gap in the stored sequence, or lies before the first stored frame
    assert attrs["n_dropped"] + first == attrs["n_dropped_queue"]
    assert attrs["queue_high_water"] == 4
    s = TrialStore.open(tmp_path / "c.zarr")
    assert s.n_frames == len(seen) == 40 - attrs["n_dropped_queue"]
    np.testing.assert_array_equal(s.root["recording"]["frame_number"][...], seen)


def test_lossless_replay_blocks_instead_of_dropping(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_frame_dir(tmp_path / "rec", ir, depth, ts)
    from kinegait.stages.source.frame_dir import FrameDirReader

    dev = ReplayDevice(FrameDirReader(src), speed=0)
    assert dev.lossless and not ReplayDevice(FrameDirReader(src), speed=1).lossless
    with new_store(tmp_path, "r.zarr") as store:
        attrs = capture_to_store(dev, store, queue_size=1, on_frame=lambda f: time.sleep(0.02))
    assert attrs["n_dropped_queue"] == 0 and attrs["n_frames"] == 6


def test_blocking_queue_waits_for_consumer() -> None:
    q = FrameQueue(1, block=True)
    q.put(1)
    done = threading.Event()
    threading.Thread(target=lambda: (q.put(2), done.set()), daemon=True).start()
    assert not done.wait(0.1)  # full: the producer waits
    assert q.get(0.1) == 1
    assert done.wait(1.0) and q.get(0.1) == 2 and q.dropped == 0
    q.close()
    assert q.put(3) is None and len(q) == 0  # closed: nothing more is taken


def test_frame_limit_and_device_error(tmp_path: Path) -> None:
    with new_store(tmp_path) as store:
        attrs = capture_to_store(FakeDevice(100), store, max_frames=10)
    assert attrs["n_frames"] == 10 and attrs["stopped_by"] == "frame limit"
    with pytest.raises(CaptureError, match="USB transfer failed"), new_store(tmp_path, "e.zarr") as store:
        capture_to_store(FakeDevice(100, fail_at=40), store)
    assert not (tmp_path / "e.zarr").exists()  # a failed capture publishes nothing


def test_replay_paces_at_recorded_rate(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_frame_dir(tmp_path / "rec", ir, depth, ts, frame_numbers=[0, 1, 2, 4, 5, 6])
    with new_store(tmp_path, "r.zarr") as store:
        store.update_info(width=512, height=424)
        t0 = time.perf_counter()
        ReplaySource({"speed": 2.0}).materialize(StageContext(trial=store.info), str(src), store)
        took = time.perf_counter() - t0
    # 6 frames spanning 5 x 33.3 ms at 2x speed: at least ~83 ms
    assert took >= 5 * 0.0333 / 2 * 0.9
    s = TrialStore.open(tmp_path / "r.zarr")
    f = s.read_frames(lazy=False)
    np.testing.assert_array_equal(f.ir, ir)
    np.testing.assert_array_equal(f.timestamp_us, ts)
    rec = s.root["recording"]
    assert rec.attrs["format"] == "replay" and rec.attrs["details"]["replayed_format"] == "frame-dir"
    assert rec.attrs["dropped_ranges"] == [[3, 3]]  # the recording's own gap survives replay
    host = rec["host_time_us"][...]
    assert (host[-1] - host[0]) / 1e6 >= 5 * 0.0333 / 2 * 0.9
    # a trial store replays too, as fast as possible
    dev = ReplayDevice(TrialStoreReader(tmp_path / "r.zarr"), speed=0)
    with new_store(tmp_path, "r2.zarr") as store:
        attrs = capture_to_store(dev, store)
    assert attrs["n_frames"] == 6
    np.testing.assert_array_equal(TrialStore.open(tmp_path / "r2.zarr").read_frames(lazy=False).depth, depth)


def test_record_command_replay(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_frame_dir(tmp_path / "rec", ir, depth, ts)
    app = typer.Typer()
    register_record(app)

    @app.command("noop")
    def _noop() -> None:  # a second command keeps typer from flattening the app
        pass

    out = tmp_path / "rec.zarr"
    r = CliRunner().invoke(app, ["record", str(out), "--replay", str(src), "--speed", "0"])
    assert r.exit_code == 0, r.output
    assert "6 frames (replay)" in r.output
    np.testing.assert_array_equal(TrialStore.open(out).read_frames(lazy=False).ir, ir)
    assert CliRunner().invoke(app, ["record", str(tmp_path / "x.zarr"), "--pipeline", "vulkan"]).exit_code == 2


def test_live_without_library_says_what_to_install(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "pylibfreenect2", None)  # import fails
    with pytest.raises(CaptureError, match=r"pylibfreenect2.*kinegait\[live\].*--replay"):
        Freenect2Device().start()
    app = typer.Typer()
    register_record(app)
    app.command("noop")(lambda: None)
    r = CliRunner().invoke(app, ["record", str(tmp_path / "x.zarr"), "--frames", "3"])
    assert r.exit_code == 1 and "kinegait[live]" in r.output
    assert not (tmp_path / "x.zarr").exists()


class _FakeLibFrame:
    def __init__(self, arr: np.ndarray, seq: int, ts: int) -> None:
        self._a, self.sequence, self.timestamp = arr, seq, ts

    def asarray(self, dtype=np.float32) -> np.ndarray:
        return self._a  # libfreenect2 hands out its own buffer


def fake_freenect2(n_frames: int, skip: tuple[int, ...] = (), devices: int = 1) -> types.ModuleType:
    """A stand-in for pylibfreenect2 with its documented API (examples/multiframe_listener.py)."""
    lib = types.ModuleType("pylibfreenect2")
    lib.FrameType = types.SimpleNamespace(Color=1, Ir=2, Depth=4)
    lib.released = []

    class Listener:
        def __init__(self, types_: int) -> None:
            assert types_ == 6
            self.seq = 100
            self.buf_ir = np.zeros((424, 512), np.float32)
            self.buf_depth = np.zeros((424, 512), np.float32)

        def hasNewFrame(self) -> bool:
            return self.seq < 100 + n_frames

        def waitForNewFrame(self):
            while self.seq - 100 in skip:
                self.seq += 1
            s = self.seq
            self.seq += 1
            self.buf_ir[:] = 70000.0 if s == 101 else s  # >65535 must clip
            self.buf_depth[:] = s + 0.4
            self.buf_depth[0, 0] = np.nan
            self.buf_depth[0, 1] = -5.0
            return {"ir": _FakeLibFrame(self.buf_ir, s, 5000 + 267 * (s - 100)),
                    "depth": _FakeLibFrame(self.buf_depth, s, 5000 + 267 * (s - 100))}

        def release(self, frames) -> None:
            lib.released.append(frames["ir"].sequence)
            self.buf_ir[:] = -1  # the driver reuses the buffer

    class Device:
        def __init__(self) -> None:
            self.listener = None
            self.closed = False

        def setIrAndDepthFrameListener(self, listener) -> None:
            self.listener = listener

        def startStreams(self, rgb: bool, depth: bool) -> None:
            assert depth and not rgb

        def getIrCameraParams(self):
            return types.SimpleNamespace(fx=365.1, fy=365.1, cx=257.3, cy=210.3, k1=0.089, k2=-0.27, k3=0.098,
                                         p1=0.0, p2=0.0)

        def stop(self) -> None:
            pass

        def close(self) -> None:
            self.closed = True

    class Freenect2:
        def enumerateDevices(self) -> int:
            return devices

        def getDeviceSerialNumber(self, i: int) -> bytes:
            return b"012345678912"

        def openDevice(self, serial, pipeline=None):
            assert pipeline == "cpu-pipeline"
            lib.device = Device()
            return lib.device

    lib.Freenect2 = Freenect2
    lib.SyncMultiFrameListener = Listener
    lib.CpuPacketPipeline = lambda: "cpu-pipeline"
    return lib


def test_live_source_with_fake_libfreenect2(tmp_path: Path, monkeypatch) -> None:
    lib = fake_freenect2(12, skip=(4, 5))
    monkeypatch.setitem(sys.modules, "pylibfreenect2", lib)
    src = KinectLiveSource({"duration_s": 0, "max_frames": 8})
    assert KinectLiveSource.accepts("kinect://") and not KinectLiveSource.accepts("/data/x.bag")
    with TrialStore.create(tmp_path / "live.zarr", TrialInfo(trial_id="l")) as store:
        src.materialize(StageContext(trial=store.info), "kinect://", store)
    s = TrialStore.open(tmp_path / "live.zarr")
    f = s.read_frames(lazy=False)
    rec = s.root["recording"]
    np.testing.assert_array_equal(rec["frame_number"][...], [100, 101, 102, 103, 106, 107, 108, 109])
    assert rec.attrs["n_dropped_device"] == 2 and rec.attrs["dropped_ranges"] == [[104, 105]]
    assert f.ir[0, 5, 5] == 100 and f.ir[1, 5, 5] == 65535  # copied before release, clipped
    assert f.depth[2, 5, 5] == 102 and f.depth[0, 0, 0] == 0 and f.depth[0, 0, 1] == 0
    np.testing.assert_array_equal(f.timestamp_us[:2], [5000 * TICK_US, 5267 * TICK_US])
    assert s.info.mirrored is True and s.info.intrinsics.cx == pytest.approx(257.3)
    assert rec.attrs["details"]["serial"] == "012345678912"
    assert lib.released[:3] == [100, 101, 102] and lib.device.closed


def test_live_no_device_message(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "pylibfreenect2", fake_freenect2(1, devices=0))
    with pytest.raises(CaptureError, match="no Kinect v2 found"):
        Freenect2Device().start()


def test_float_conversions() -> None:
    np.testing.assert_array_equal(ir_to_uint16(np.array([-3.0, 0.4, 100.6, 7e4, np.nan])), [0, 0, 101, 65535, 0])
    np.testing.assert_array_equal(depth_to_uint16(np.array([np.nan, -1.0, 0.0, 499.5, 4500.2, np.inf, 7e4])),
                                  [0, 0, 0, 500, 4500, 0, 0])
