"""Source: live Kinect v2 capture through libfreenect2 (``pylibfreenect2``, optional extra ``kinegait[live]``).

The device is wrapped as a capture device (:mod:`kinegait.stages.common.capture`): one device
thread owns the ``SyncMultiFrameListener(Ir | Depth)`` and, per frame, waits for it, copies IR
and depth to numpy *before* ``release`` (the driver reuses its buffers), and hands the copy to
a bounded queue; the writer streams the queue into the trial store in chunks.

Facts used (kinect_v2.md sections 1.1 and 4; libfreenect2 frame_listener.hpp):
IR and depth of one frame come from the same depth packet and share ``sequence`` and
``timestamp``; the timestamp counts 0.125 ms ticks (about 266.7 per frame at 30 Hz), so
``device_timestamp_us = timestamp * 125``; IR is float 0..65535 and depth float mm with
non-positive / NaN = invalid; images are horizontally mirrored (``mirrored = True``);
intrinsics come from ``getIrCameraParams()`` after start.

``pylibfreenect2`` is imported only when capture starts, so the default install never needs it.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np
from kinegait.stages.common.capture import CaptureError, DeviceFrame, capture_to_store
from kinegait.stages.common.recording import RecordingMeta
from pydantic import Field

from kinegait.stage import SourceStage, StageConfig, StageContext
from kinegait.store import TrialStore
from kinegait.trial import Intrinsics

#: libfreenect2 timestamp tick (frame_listener.hpp: "units of 0.125 ms").
TICK_US = 125
INSTALL_HINT = (
    "live Kinect v2 capture needs libfreenect2 and its Python binding pylibfreenect2: build libfreenect2 from "
    "source (https://github.com/OpenKinect/libfreenect2; needs CMake, libusb-1.0-0-dev, libturbojpeg0-dev; it is "
    "not packaged in Debian), then `LIBFREENECT2_INSTALL_PREFIX=/usr/local pip install 'kinegait[live]'`. "
    "Without a device, use `kinegait record OUT.zarr --replay RECORDING` or the `replay` source."
)
PIPELINES = {"cpu": "CpuPacketPipeline", "opengl": "OpenGLPacketPipeline", "opencl": "OpenCLPacketPipeline",
             "cuda": "CudaPacketPipeline"}


def import_freenect2() -> Any:
    """The ``pylibfreenect2`` module, or a :class:`CaptureError` saying what to install."""
    try:
        import pylibfreenect2
    except ImportError as exc:
        raise CaptureError(f"{INSTALL_HINT} (import failed: {exc})") from exc
    return pylibfreenect2


def ir_to_uint16(ir: np.ndarray) -> np.ndarray:
    """libfreenect2 float IR (0..65535) to uint16 counts (rounded, clipped)."""
    a = np.nan_to_num(np.asarray(ir, dtype=np.float32), nan=0.0)
    return np.rint(np.clip(a, 0, 65535)).astype(np.uint16)


def depth_to_uint16(depth_mm: np.ndarray) -> np.ndarray:
    """libfreenect2 float depth in mm to uint16 mm; NaN, inf, <= 0 and > 65535 become 0 (invalid)."""
    a = np.asarray(depth_mm, dtype=np.float32)
    bad = ~np.isfinite(a) | (a <= 0) | (a > 65535)
    return np.rint(np.where(bad, 0, a)).astype(np.uint16)


class Freenect2Device:
    """A Kinect v2 through pylibfreenect2, as a capture device (see the module docstring)."""

    def __init__(self, serial: str | None = None, pipeline: Literal["cpu", "opengl", "opencl", "cuda"] = "cpu",
                 poll_s: float = 0.002) -> None:
        self.serial = serial
        self.pipeline_name = pipeline
        self.poll_s = poll_s
        self._fn: Any = None
        self._device: Any = None
        self._listener: Any = None
        self._lib: Any = None

    @property
    def exhausted(self) -> bool:
        return False

    def start(self) -> RecordingMeta:
        lib = import_freenect2()
        self._lib = lib
        fn = lib.Freenect2()
        if fn.enumerateDevices() <= 0:
            raise CaptureError("no Kinect v2 found: check the USB 3 connection and power, the udev rules of "
                               "libfreenect2 (platform/linux/udev), and that no other program holds the device")
        serial = self.serial or fn.getDeviceSerialNumber(0)
        if isinstance(serial, bytes):
            serial = serial.decode()
        try:
            pipeline = getattr(lib, PIPELINES[self.pipeline_name])()
        except (AttributeError, RuntimeError) as exc:
            raise CaptureError(f"libfreenect2 pipeline {self.pipeline_name!r} is not available in this build: {exc}; "
                               "use pipeline cpu") from exc
        device = fn.openDevice(serial, pipeline=pipeline)
        if device is None:
            raise CaptureError(f"cannot open Kinect v2 {serial}")
        listener = lib.SyncMultiFrameListener(lib.FrameType.Ir | lib.FrameType.Depth)
        device.setIrAndDepthFrameListener(listener)
        device.startStreams(rgb=False, depth=True)
        self._fn, self._device, self._listener = fn, device, listener
        p = device.getIrCameraParams()
        k = Intrinsics(fx=float(p.fx), fy=float(p.fy), cx=float(p.cx), cy=float(p.cy), k1=float(p.k1),
                       k2=float(p.k2), k3=float(p.k3), p1=float(p.p1), p2=float(p.p2))
        return RecordingMeta(format="kinect-live", path=f"kinect://{serial}", width=512, height=424,
                             frame_rate_hz=30.0, depth_unit_mm=1.0, mirrored=True, intrinsics=k,
                             sensor="kinect-v2",
                             details={"serial": serial, "pipeline": self.pipeline_name,
                                      "timestamps": "device timestamp x 0.125 ms, us"})

    def read(self, timeout_s: float) -> DeviceFrame | None:
        listener = self._listener
        deadline = time.monotonic() + timeout_s
        while not listener.hasNewFrame():
            if time.monotonic() >= deadline:
                return None
            time.sleep(self.poll_s)
        frames = listener.waitForNewFrame()
        try:
            ir_f, depth_f = frames["ir"], frames["depth"]
            # Copy before release: libfreenect2 reuses the frame buffers.
            ir = ir_to_uint16(ir_f.asarray(np.float32))
            depth = depth_to_uint16(depth_f.asarray(np.float32))
            seq, ticks = int(ir_f.sequence), int(ir_f.timestamp)
        finally:
            listener.release(frames)
        return DeviceFrame(sequence=seq, ir=ir, depth=depth, device_timestamp_us=ticks * TICK_US)

    def stop(self) -> None:
        if self._device is not None:
            try:
                self._device.stop()
            finally:
                self._device.close()
                self._device = None


class KinectLiveSource(SourceStage):
    """Capture IR + depth live from a Kinect v2 (libfreenect2); input ``kinect://`` or ``kinect://SERIAL``."""

    name = "kinect-live"
    version = "1"

    class Config(StageConfig):
        duration_s: float = Field(10.0, ge=0, description="capture length, s (0 = until max_frames)")
        max_frames: int = Field(0, ge=0, description="stop after this many frames (0 = no limit)")
        pipeline: Literal["cpu", "opengl", "opencl", "cuda"] = Field("cpu", description="libfreenect2 depth "
                                                                                        "pipeline")
        queue_size: int = Field(64, ge=1, description="frames buffered between the device thread and the writer")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    @classmethod
    def accepts(cls, src: str) -> bool:
        return src.startswith("kinect://")

    def trial_id(self, src: str) -> str:
        return time.strftime("live-%Y%m%d-%H%M%S")

    def fingerprint(self, src: str) -> str:
        # Every run is a new capture: never reuse an earlier recording for the same input.
        return f"{src}@{time.time_ns()}"

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        if not self.accepts(src):
            raise CaptureError(f"{src}: expected kinect:// or kinect://SERIAL")
        c = self.config
        if not c.duration_s and not c.max_frames:
            raise CaptureError(f"{src}: give duration_s or max_frames (a pipeline run cannot capture forever)")
        serial = src[len("kinect://"):] or None
        capture_to_store(Freenect2Device(serial=serial, pipeline=c.pipeline), store,
                         max_frames=c.max_frames or None, duration_s=c.duration_s or None, queue_size=c.queue_size)


__all__ = ["Freenect2Device", "KinectLiveSource", "depth_to_uint16", "import_freenect2", "ir_to_uint16"]
