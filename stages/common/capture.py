"""Capture loop shared by live Kinect capture and replay: a device thread, a bounded queue, a writer.

Structure (kinect_v2.md section 4, "How a live source should be structured"):

1. a **device thread** calls ``device.read(timeout_s)``; the device has copied the frame out
   of the driver's buffers (libfreenect2: copy before ``release``) and stamped it with its
   ``sequence`` number and device timestamp; the thread adds the host monotonic time;
2. a **bounded queue** between thread and writer. When it is full the *oldest* queued frame
   is dropped (the newest frames matter for live work; every loss is counted);
3. the **writer** (the calling thread) takes frames off the queue and streams them into the
   trial store in chunks (:class:`RecordingSink` over the core FramesWriter).

Dropped frames are detected from sequence numbers: a step of more than 1 between stored
frames means frames were lost, either by the device/driver (gap already present when the
frame arrived: ``n_dropped_device``) or by the queue (``n_dropped_queue``).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from kinegait.stages.common.recording import RawFrame, RecordingError, RecordingMeta, RecordingSink

if TYPE_CHECKING:
    from kinegait.store import TrialStore


class CaptureError(RuntimeError):
    """The device cannot be opened or failed while streaming (message says what to do)."""


@dataclass(frozen=True)
class DeviceFrame:
    """One frame as a device delivers it (arrays already copied, uint16)."""

    sequence: int
    ir: np.ndarray
    depth: np.ndarray
    device_timestamp_us: int


class CaptureDevice(Protocol):
    """What the capture loop needs from a device (libfreenect2, replay, test fakes)."""

    def start(self) -> RecordingMeta:
        """Open and start streaming; return the recording facts (size, rate, intrinsics, mirroring)."""
        ...

    def read(self, timeout_s: float) -> DeviceFrame | None:
        """The next frame, or None when none arrived within ``timeout_s``."""
        ...

    @property
    def exhausted(self) -> bool:
        """True when the device will deliver no more frames (end of a replay)."""
        ...

    def stop(self) -> None:
        """Stop streaming and release the device."""
        ...


class FrameQueue:
    """A bounded FIFO that drops its oldest item when full, or blocks with ``block=True`` (thread-safe).

    Live devices cannot wait (the driver drops frames itself), so they use drop-oldest; a
    lossless source (a replay as fast as possible) blocks instead, so nothing is lost.
    """

    def __init__(self, maxsize: int, block: bool = False) -> None:
        if maxsize < 1:
            raise ValueError("queue size must be >= 1")
        self.maxsize = maxsize
        self.block = block
        self._items: collections.deque[Any] = collections.deque()
        self._cv = threading.Condition()
        self.dropped = 0
        self.high_water = 0
        self.closed = False

    def put(self, item: Any) -> Any | None:
        """Append ``item``; returns the dropped oldest item when the queue was full."""
        with self._cv:
            dropped = None
            while self.block and len(self._items) >= self.maxsize and not self.closed:
                self._cv.wait(0.1)
            if self.closed:
                return None  # capture is over: the frame is not wanted, and not a loss
            if len(self._items) >= self.maxsize:
                dropped = self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.high_water = max(self.high_water, len(self._items))
            self._cv.notify()
            return dropped

    def get(self, timeout_s: float) -> Any | None:
        """The oldest item, or None after ``timeout_s`` (or when closed and empty)."""
        with self._cv:
            if not self._items and not self.closed:
                self._cv.wait(timeout_s)
            if not self._items:
                return None
            item = self._items.popleft()
            self._cv.notify_all()  # a blocked producer may go on
            return item

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()

    def __len__(self) -> int:
        with self._cv:
            return len(self._items)


class CaptureSession:
    """Runs a device in its own thread and hands out its frames (as :class:`RawFrame`)."""

    def __init__(self, device: CaptureDevice, *, queue_size: int = 64, read_timeout_s: float = 0.5) -> None:
        self.device = device
        # Devices that can wait (replay as fast as possible) say so with ``lossless = True``.
        self.queue = FrameQueue(queue_size, block=bool(getattr(device, "lossless", False)))
        self.read_timeout_s = read_timeout_s
        self.meta: RecordingMeta | None = None
        self.received = 0
        self.timeouts = 0
        self.dropped_device = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_seq: int | None = None

    def open(self) -> RecordingMeta:
        """Start the device (not yet the thread); returns its recording facts."""
        self.meta = self.device.start()
        return self.meta

    def start(self) -> RecordingMeta:
        """Start the device (unless :meth:`open` did) and the device thread."""
        if self.meta is None:
            self.open()
        assert self.meta is not None
        self._thread = threading.Thread(target=self._run, name="kinegait-capture", daemon=True)
        self._thread.start()
        return self.meta

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                f = self.device.read(self.read_timeout_s)
                if f is None:
                    if self.device.exhausted:
                        break
                    self.timeouts += 1
                    continue
                host_us = time.monotonic_ns() // 1000
                if self._last_seq is not None and f.sequence > self._last_seq + 1:
                    self.dropped_device += f.sequence - self._last_seq - 1
                self._last_seq = f.sequence
                self.received += 1
                self.queue.put(RawFrame(number=int(f.sequence), ir=f.ir, depth=f.depth,
                                        timestamp_us=int(f.device_timestamp_us), host_time_us=int(host_us)))
        except BaseException as exc:  # handed to the writer thread, which re-raises it
            self.error = exc
        finally:
            self.queue.close()

    def frames(self) -> Any:
        """Frames until the device is exhausted or :meth:`stop` is called (re-raises device errors)."""
        while True:
            item = self.queue.get(0.1)
            if item is not None:
                yield item
                continue
            if self.queue.closed and not len(self.queue):
                break
        if self.error is not None:
            err = self.error
            if isinstance(err, CaptureError | RecordingError):
                raise err
            raise CaptureError(f"capture device failed: {type(err).__name__}: {err}") from err

    def stop(self) -> None:
        self._stop.set()
        self.queue.close()  # releases a producer blocked on a full lossless queue
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        try:
            self.device.stop()
        finally:
            self.queue.close()


def capture_to_store(device: CaptureDevice, store: TrialStore, *, max_frames: int | None = None,
                     duration_s: float | None = None, queue_size: int = 64, block_frames: int = 32,
                     on_frame: Callable[[RawFrame], None] | None = None, progress: bool = False) -> dict[str, Any]:
    """Capture from ``device`` into ``store`` until ``max_frames``, ``duration_s``, the device's end or Ctrl-C.

    ``on_frame`` is called in the writer thread for every stored frame (processing that must
    keep up with the device; when it is too slow the queue overflows and frames are counted as
    ``n_dropped_queue``). Returns the ``recording/`` attributes, including throughput figures.
    """
    session = CaptureSession(device, queue_size=queue_size)
    meta = session.open()
    try:
        # Arrays first, then frames: store set-up must not cost the first frames.
        sink = RecordingSink(store, meta, block_frames=block_frames)
    except BaseException:
        device.stop()
        raise
    session.start()
    t0 = time.perf_counter()
    stopped_by = "end of stream"
    n = 0
    try:
        for f in session.frames():
            sink.add(f)
            if on_frame is not None:
                on_frame(f)
            n += 1
            if progress and n % 30 == 0:
                print(f"\r{n} frames, queue {len(session.queue)}/{queue_size}, lost {session.queue.dropped}",
                      end="", flush=True)
            if max_frames is not None and n >= max_frames:
                stopped_by = "frame limit"
                break
            if duration_s is not None and time.perf_counter() - t0 >= duration_s:
                stopped_by = "duration"
                break
    except KeyboardInterrupt:
        stopped_by = "interrupt"
    finally:
        session.stop()
    elapsed = time.perf_counter() - t0
    if progress:
        print()
    if not sink.numbers:
        raise CaptureError(f"{meta.path}: no frames captured ({session.timeouts} read timeouts)")
    host = np.asarray(sink.host_us, dtype=np.int64)
    stats = {
        "stopped_by": stopped_by,
        "n_received": int(session.received),
        "n_dropped_device": int(session.dropped_device),
        "n_dropped_queue": int(session.queue.dropped),
        "queue_size": int(queue_size),
        "queue_high_water": int(session.queue.high_water),
        "read_timeouts": int(session.timeouts),
        "elapsed_s": float(elapsed),
        "achieved_rate_hz": float(n / elapsed) if elapsed > 0 else 0.0,
        "host_interval_ms_p95": float(np.percentile(np.diff(host), 95) / 1000) if host.size > 2 else 0.0,
    }
    return sink.close(**stats)


__all__ = ["CaptureDevice", "CaptureError", "CaptureSession", "DeviceFrame", "FrameQueue", "capture_to_store"]
