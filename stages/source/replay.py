"""Source: replay any recording (or trial store) through the live capture path at its recorded rate.

:class:`ReplayDevice` implements the capture-device interface of
:mod:`kinegait.stages.common.capture`: frames are released at their recorded timestamps
divided by ``speed`` (0 = as fast as possible), with their recorded frame numbers as sequence
numbers. Running it through :func:`capture_to_store` exercises the device thread, the bounded
queue, drop detection and streaming writes exactly as a live Kinect does, so the live path
and whether processing keeps up with 30 frames/s are tested without hardware.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

from kinegait.stages.common.capture import DeviceFrame, capture_to_store
from kinegait.stages.common.recording import RawFrame, RecordingMeta, RecordingReader
from kinegait.stages.source.recording import detect_format, open_recording
from pydantic import Field

from kinegait.stage import SourceStage, StageConfig, StageContext
from kinegait.store import TrialStore


class ReplayDevice:
    """A recording played back as a capture device (paced by the recorded timestamps)."""

    def __init__(self, reader: RecordingReader, *, speed: float = 1.0) -> None:
        if speed < 0:
            raise ValueError("speed must be >= 0 (0 = as fast as possible)")
        self.reader = reader
        self.speed = float(speed)
        self._it: Iterator[RawFrame] | None = None
        self._t0_host: float | None = None
        self._t0_rec: int | None = None
        self._done = False

    def start(self) -> RecordingMeta:
        meta = self.reader.meta
        self._it = iter(self.reader.frames())
        return RecordingMeta(**{**meta.__dict__, "details": {**meta.details, "replayed_format": meta.format},
                                "format": "replay"})

    @property
    def exhausted(self) -> bool:
        return self._done

    @property
    def lossless(self) -> bool:
        """As fast as possible = wait for the writer (nothing lost); paced replay behaves like a live device."""
        return self.speed == 0

    def read(self, timeout_s: float) -> DeviceFrame | None:
        if self._it is None:
            raise RuntimeError("ReplayDevice.read before start")
        if self._done:
            return None
        try:
            f = next(self._it)
        except StopIteration:
            self._done = True
            return None
        if self.speed > 0:
            now = time.perf_counter()
            if self._t0_host is None:
                self._t0_host, self._t0_rec = now, f.timestamp_us
            due = self._t0_host + (f.timestamp_us - (self._t0_rec or 0)) / 1e6 / self.speed
            if due > now:
                time.sleep(due - now)
        return DeviceFrame(sequence=f.number, ir=f.ir, depth=f.depth, device_timestamp_us=f.timestamp_us)

    def stop(self) -> None:
        self._done = True
        self.reader.close()


class ReplaySource(SourceStage):
    """Stream a recording or trial store through the live capture interface at its recorded frame rate."""

    name = "replay"
    version = "2"  # 2: a frame directory's timestamps.csv starting below zero is shifted to start at 0 (frame-dir 2)

    class Config(StageConfig):
        speed: float = Field(1.0, ge=0, description="playback speed factor (1 = recorded rate; 0 = as fast as "
                                                    "possible)")
        queue_size: int = Field(64, ge=1, description="frames buffered between the device thread and the writer")
        max_frames: int = Field(0, ge=0, description="stop after this many frames (0 = whole recording)")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    @classmethod
    def accepts(cls, src: str) -> bool:
        return detect_format(src) is not None

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        device = ReplayDevice(open_recording(src), speed=self.config.speed)
        capture_to_store(device, store, max_frames=self.config.max_frames or None, queue_size=self.config.queue_size)


__all__ = ["ReplayDevice", "ReplaySource"]
