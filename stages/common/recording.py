"""Shared pieces of the recorded-data readers: a reader interface, frame records, store writing.

Every reader (frame directory, ROS bag, Azure Kinect MKV, live device, replay) yields
:class:`RawFrame` records and describes itself with :class:`RecordingMeta`; one function,
:func:`write_recording`, streams any reader into a trial store, so all formats produce the
same store layout:

* ``frames/`` (core): ``ir``, ``depth`` (uint16, as recorded; depth in units of
  ``depth_unit_mm``) and ``timestamp_us`` (int64, the recording's clock, microseconds);
* ``recording/`` (this module): ``frame_number`` (int64, the recording's own frame or
  sequence number of each stored frame; gaps are dropped frames), optional ``host_time_us``
  (int64, host clock at reception, live capture only), and attributes ``format``, ``path``,
  ``n_frames``, ``n_dropped``, ``dropped_ranges`` (list of [first, last] missing frame
  numbers), ``mirrored_as_recorded`` and reader-specific ``details``.

Orientation: images are stored as recorded and ``TrialInfo.mirrored`` says whether they are
horizontally flipped (libfreenect2 raw output is; iai_kinect2 and the Azure Kinect are not).
With ``unmirror=True`` mirrored recordings are flipped back and ``cx`` becomes ``W - 1 - cx``
(the pixel-centre convention: u = 0 is the first column's centre).
"""

from __future__ import annotations

import abc
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np

from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, Intrinsics, SceneCalibration, fact_problems

if TYPE_CHECKING:
    from kinegait.store import TrialStore

RECORDING_GROUP = "recording"


class RecordingError(ValueError):
    """A recording cannot be read; the message names the file (and frame or line) and what was expected."""


@dataclass(frozen=True)
class RecordingMeta:
    """What a recording says about itself (maps onto :class:`kinegait.trial.TrialInfo`)."""

    format: str
    path: str
    width: int = 512
    height: int = 424
    frame_rate_hz: float = 30.0
    depth_unit_mm: float = 1.0
    mirrored: bool = False
    intrinsics: Intrinsics = KINECT_V2_DEFAULT_INTRINSICS
    sensor: str = "kinect-v2"
    floor_corners_camera_m: list[list[float]] | None = None
    details: dict[str, Any] = field(default_factory=dict)
    #: The recording's own trial and subject ids where it has them (a trial store does).
    trial_id: str | None = None
    subject_id: str | None = None
    #: Where a fact came from, for errors: ``"intrinsics"`` / ``"scene"`` / ``"frame_rate_hz"`` ... -> a
    #: file (``DIR/calib_ir.yaml``) or a file and topic; ``"*"`` for any other fact; else :attr:`path`.
    sources: dict[str, str] = field(default_factory=dict)


def check_meta(meta: RecordingMeta) -> None:
    """Refuse facts no stage can use (:func:`kinegait.trial.fact_problems`: a focal length that is NaN,
    0 or negative, an infinite rate, floor corners in mm ...), naming where they came from.

    Without it such a recording was imported as a good store and failed stages later (an
    OverflowError in identify, "undistortion did not converge" in clean) or ran to wrong figures."""
    problems = fact_problems(frame_rate_hz=meta.frame_rate_hz, depth_unit_mm=meta.depth_unit_mm, width=meta.width,
                             height=meta.height, intrinsics=meta.intrinsics,
                             floor_corners_camera_m=meta.floor_corners_camera_m)
    if problems:
        key, why = problems[0]
        head = key.split(".")[0]
        where = meta.sources.get(head) or meta.sources.get("*") or meta.path
        more = f" (and {len(problems) - 1} more: {', '.join(k for k, _ in problems[1:])})" if len(problems) > 1 else ""
        raise RecordingError(f"{where}: {key}: {why}{more}")


@dataclass(frozen=True)
class RawFrame:
    """One synchronised IR + depth frame.

    ``number`` is the recording's own frame (or sequence) number: consecutive frames differ
    by 1, a larger step means dropped frames. ``timestamp_us`` is the recording clock (device
    or ROS time), ``host_time_us`` the host's monotonic clock at reception (live only).
    """

    number: int
    ir: np.ndarray
    depth: np.ndarray
    timestamp_us: int
    host_time_us: int | None = None


class RecordingReader(abc.ABC):
    """A recorded trial in some file format; iterate :meth:`frames` for its frames in order."""

    #: Short format name, e.g. ``"frame-dir"``.
    format: ClassVar[str] = ""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    @abc.abstractmethod
    def accepts(cls, path: str | Path) -> bool:
        """Whether ``path`` looks like a recording of this format (cheap: names, magic bytes)."""

    @property
    @abc.abstractmethod
    def meta(self) -> RecordingMeta:
        """Recording facts (size, rate, intrinsics, orientation)."""

    @abc.abstractmethod
    def frames(self) -> Iterator[RawFrame]:
        """The frames in recording order (validated; errors name the file and frame)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release open files."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------ helpers
def dropped_ranges(numbers: np.ndarray) -> list[list[int]]:
    """Missing runs ``[first, last]`` between consecutive frame numbers (sorted, unique input)."""
    numbers = np.asarray(numbers, dtype=np.int64)
    if numbers.size < 2:
        return []
    steps = np.diff(numbers)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        raise RecordingError(f"frame numbers not increasing: {numbers[i]} then {numbers[i + 1]}")
    gaps = np.nonzero(steps > 1)[0]
    return [[int(numbers[i] + 1), int(numbers[i + 1] - 1)] for i in gaps]


#: A timestamp step longer than this many frame intervals means dropped frames (jitter is far smaller).
GAP_FRAME_INTERVALS = 1.5


def frame_numbers_from_timestamps(timestamp_us: np.ndarray, frame_rate_hz: float) -> np.ndarray:
    """Frame numbers (int64, from 0) for frames that carry no number of their own, from their
    timestamps: a step longer than :data:`GAP_FRAME_INTERVALS` nominal frame intervals
    (1 / ``frame_rate_hz``) skips ``round(step / interval) - 1`` numbers (at least one), so
    :func:`dropped_ranges` sees the dropped frames. A 67 ms step at 30 Hz is one dropped frame."""
    ts = np.asarray(timestamp_us, dtype=np.int64)
    if ts.size == 0:
        return np.zeros(0, np.int64)
    if not np.isfinite(frame_rate_hz) or frame_rate_hz <= 0:
        raise RecordingError(f"frame rate {frame_rate_hz} Hz: cannot tell dropped frames from the timestamps")
    interval = 1e6 / float(frame_rate_hz)
    steps = np.diff(ts).astype(np.float64)
    inc = np.where(steps > GAP_FRAME_INTERVALS * interval, np.maximum(2, np.rint(steps / interval)), 1)
    return np.concatenate([[0], np.cumsum(inc.astype(np.int64))])


def unmirror_intrinsics(k: Intrinsics, width: int) -> Intrinsics:
    """Intrinsics of a horizontally flipped image: ``cx -> W - 1 - cx``, ``p2 -> -p2``.

    Flipping negates the normalised x. In OpenCV's model (x_d = x kr + 2 p1 x y + p2 (r^2 + 2 x^2),
    y_d = y kr + p1 (r^2 + 2 y^2) + 2 p2 x y) the flipped image is described exactly by the same
    k1..k3 and p1 with p2 negated.
    """
    return k.model_copy(update={"cx": (width - 1) - k.cx, "p2": -k.p2})


def check_frame_array(arr: np.ndarray, what: str, where: str, height: int, width: int) -> np.ndarray:
    """``arr`` as a (height, width) uint16 image, or a :class:`RecordingError` naming ``where``."""
    a = np.asarray(arr)
    if a.dtype != np.uint16:
        raise RecordingError(f"{where}: {what} has dtype {a.dtype}, expected 16-bit unsigned (uint16)")
    if a.ndim != 2:
        raise RecordingError(f"{where}: {what} has shape {a.shape}, expected a single-channel image")
    if a.shape != (height, width):
        raise RecordingError(f"{where}: {what} is {a.shape[1]}x{a.shape[0]} px, expected {width}x{height}")
    return a


def info_updates(meta: RecordingMeta, *, unmirror: bool = False) -> dict[str, Any]:
    """TrialInfo fields a recording determines."""
    k = meta.intrinsics
    mirrored = meta.mirrored
    if unmirror and mirrored:
        k = unmirror_intrinsics(k, meta.width)
        mirrored = False
    return {
        "sensor": meta.sensor,
        "width": int(meta.width),
        "height": int(meta.height),
        "frame_rate_hz": float(meta.frame_rate_hz),
        "depth_unit_mm": float(meta.depth_unit_mm),
        "mirrored": bool(mirrored),
        "intrinsics": k,
        "scene": SceneCalibration(floor_corners_camera_m=meta.floor_corners_camera_m),
    }


class RecordingSink:
    """Streams :class:`RawFrame` records into a trial store (frames + ``recording/`` group).

    Frames are buffered into whole store chunks by the core :class:`FramesWriter`; frame
    numbers and host times are kept (small) and written by :meth:`close`.
    """

    def __init__(self, store: TrialStore, meta: RecordingMeta, *, unmirror: bool = False,
                 block_frames: int = 32) -> None:
        check_meta(meta)
        self.store = store
        self.meta = meta
        self.flip = bool(unmirror and meta.mirrored)
        store.update_info(**info_updates(meta, unmirror=unmirror))
        self.writer = store.frames_writer(meta.height, meta.width)
        self.block_frames = max(1, int(block_frames))
        self._ir: list[np.ndarray] = []
        self._depth: list[np.ndarray] = []
        self._ts: list[int] = []
        self.numbers: list[int] = []
        self.host_us: list[int] = []
        self._last_ts: int | None = None

    def add(self, frame: RawFrame) -> None:
        if self.numbers and frame.number <= self.numbers[-1]:
            raise RecordingError(f"{self.meta.path}: frame number {frame.number} follows {self.numbers[-1]} "
                                 "(expected increasing frame numbers)")
        if self._last_ts is not None and frame.timestamp_us <= self._last_ts:
            # two frames at one time: zero time steps, refused by the events stage after three stages ran
            raise RecordingError(f"{self.meta.path}: frame {frame.number}: timestamp {frame.timestamp_us} us is "
                                 f"{'the same as' if frame.timestamp_us == self._last_ts else 'earlier than'} the "
                                 f"previous frame's {self._last_ts} us (expected increasing timestamps)")
        self._last_ts = int(frame.timestamp_us)
        ir, depth = frame.ir, frame.depth
        if self.flip:
            ir, depth = ir[:, ::-1], depth[:, ::-1]
        self._ir.append(ir)
        self._depth.append(depth)
        self._ts.append(int(frame.timestamp_us))
        self.numbers.append(int(frame.number))
        if frame.host_time_us is not None:
            self.host_us.append(int(frame.host_time_us))
        if len(self._ts) >= self.block_frames:
            self._flush()

    def add_all(self, frames: Iterable[RawFrame]) -> None:
        for f in frames:
            self.add(f)

    def _flush(self) -> None:
        if self._ts:
            self.writer.append(np.stack(self._ir), np.stack(self._depth), np.asarray(self._ts, np.int64))
            self._ir, self._depth, self._ts = [], [], []

    def close(self, **extra_attrs: Any) -> dict[str, Any]:
        """Flush, write ``recording/`` and return its attributes."""
        self._flush()
        numbers = np.asarray(self.numbers, np.int64)
        ranges = dropped_ranges(numbers)
        g = self.store.group(RECORDING_GROUP)
        fn = g.create_array("frame_number", shape=numbers.shape, dtype="int64",
                            chunks=(max(1, min(4096, numbers.size)),), dimension_names=("frame",), overwrite=True)
        if numbers.size:
            fn[...] = numbers
        if self.host_us:
            if len(self.host_us) != numbers.size:
                raise RecordingError(f"{self.meta.path}: host times for {len(self.host_us)} of {numbers.size} frames")
            h = np.asarray(self.host_us, np.int64)
            ht = g.create_array("host_time_us", shape=h.shape, dtype="int64", chunks=(max(1, min(4096, h.size)),),
                                dimension_names=("frame",), overwrite=True)
            ht[...] = h
        attrs = {
            "format": self.meta.format,
            "path": self.meta.path,
            "n_frames": int(numbers.size),
            "n_dropped": int(sum(b - a + 1 for a, b in ranges)),
            "dropped_ranges": ranges,
            "mirrored_as_recorded": bool(self.meta.mirrored),
            "unmirrored": self.flip,
            "details": self.meta.details,
            **extra_attrs,
        }
        g.attrs.update(attrs)
        return attrs


def reader_counts(reader: Any) -> dict[str, int]:
    """The ``recording/`` attributes of what a reader left out, where it counts them: messages it
    could not pair (``unpaired_messages``, ROS bags) and pairs skipped in an earlier pair's frame
    slot (``same_slot_pairs``, ROS bags without header seq)."""
    return {key: int(getattr(reader, attr)) for attr, key in (("unpaired", "unpaired_messages"),
                                                                 ("same_slot", "same_slot_pairs"))
            if hasattr(reader, attr)}


def write_recording(reader: RecordingReader, store: TrialStore, *, unmirror: bool = False,
                    max_frames: int | None = None) -> dict[str, Any]:
    """Stream every frame of ``reader`` into ``store``; returns the ``recording/`` attributes.

    Use inside :meth:`TrialStore.create`, so a reader error leaves no complete-looking store.
    """
    sink = RecordingSink(store, reader.meta, unmirror=unmirror)
    for i, f in enumerate(reader.frames()):
        if max_frames is not None and i >= max_frames:
            break
        sink.add(f)
    if not sink.numbers:
        unpaired = reader_counts(reader).get("unpaired_messages", 0)
        # "no frames" of a recording full of images that never paired sent the user looking for an empty file
        why = (f" ({unpaired} IR or depth image(s) without a partner at the same time: one of the two streams is "
               "missing or its times never match)") if unpaired else ""
        raise RecordingError(f"{reader.path}: no frames{why}")
    return sink.close()


def meta_from_store_info(info: Any, fmt: str, path: str) -> RecordingMeta:
    """A :class:`RecordingMeta` describing a trial store's frames (for replay)."""
    return RecordingMeta(format=fmt, path=path, width=info.width, height=info.height,
                         frame_rate_hz=info.frame_rate_hz, depth_unit_mm=info.depth_unit_mm,
                         mirrored=info.mirrored, intrinsics=info.intrinsics, sensor=info.sensor,
                         floor_corners_camera_m=info.scene.floor_corners_camera_m,
                         trial_id=info.trial_id, subject_id=info.subject_id)


__all__ = [
    "RECORDING_GROUP",
    "RawFrame",
    "RecordingError",
    "RecordingMeta",
    "RecordingReader",
    "RecordingSink",
    "check_meta",
    "check_frame_array",
    "dropped_ranges",
    "frame_numbers_from_timestamps",
    "info_updates",
    "kinect_like_frames",
    "meta_from_store_info",
    "unmirror_intrinsics",
    "write_recording",
]


def kinect_like_frames(n_frames: int, seed: int = 0, height: int = 424, width: int = 512,
                       n_markers: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kinect-v2-like IR/depth stacks for tests and benchmarks (not a physical simulation).

    A back wall at 4 m, a floor, a walking "body" slab at 2.5 m moving 1.2 m/s, axial noise of
    1.5-3 mm (the size of Fankhauser et al. 2015's sigma_z at 1-3 m), depth 0 outside
    (500, 4500] mm, IR ~ 1/z^2 with sqrt-signal noise, and saturated markers (IR 65535, depth 0).
    Returns ``(ir, depth, timestamp_us)`` with 33 333 us frame spacing.
    """
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    base = np.full((height, width), 4000.0, np.float32)
    floor_rows = v > height * 0.62
    base[floor_rows] = 1200.0 + 2800.0 * (height - v[floor_rows]) / (height * 0.38)
    ir = np.empty((n_frames, height, width), np.uint16)
    depth = np.empty((n_frames, height, width), np.uint16)
    mu = rng.uniform(0, width, n_markers)
    mv = rng.uniform(height * 0.2, height * 0.8, n_markers)
    for t in range(n_frames):
        z = base.copy()
        x0 = (40 + 12 * t) % (width + 120) - 60
        body = (np.abs(u - x0) < 45) & (v > 60) & (v < height * 0.8)
        z[body] = 2500.0 + 30.0 * np.sin(u[body] / 9.0)
        sigma = 1.5 - 0.5 * z / 1000 + 0.3 * (z / 1000) ** 2
        zn = z + rng.standard_normal(z.shape, dtype=np.float32) * sigma
        zn[(zn <= 500) | (zn > 4500)] = 0
        amp = 3.0e10 / np.maximum(z, 500.0) ** 2
        irn = amp + rng.standard_normal(z.shape, dtype=np.float32) * np.sqrt(amp) * 2.0
        d = np.clip(zn, 0, 65535).astype(np.uint16)
        i = np.clip(irn, 0, 65535).astype(np.uint16)
        for k in range(n_markers):
            cu = (mu[k] + 12 * t) % width
            r2 = (u - cu) ** 2 + (v - mv[k]) ** 2
            disc = r2 < 9.0
            i[disc] = 65535
            d[disc] = 0
        ir[t] = i
        depth[t] = d
    ts = np.arange(n_frames, dtype=np.int64) * 33_333 + 1_000_000
    return ir, depth, ts
