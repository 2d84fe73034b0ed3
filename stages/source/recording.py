"""Source: any recorded trial, format detected from the input (frame directory, ROS bag, Azure MKV).

One pipeline spec then reads every recording a clinic has::

    source: {use: recording}

Detection asks each reader's ``accepts`` (names and magic bytes only, nothing decoded), in
the order of :data:`FORMATS`. A kinegait trial store given as input is copied frame by frame
(the runner uses a store in place when the store itself is the trial's store).
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
from kinegait.stages.common.recording import (
    RECORDING_GROUP,
    RawFrame,
    RecordingError,
    RecordingMeta,
    RecordingReader,
    frame_numbers_from_timestamps,
    meta_from_store_info,
    reader_counts,
    write_recording,
)
from kinegait.stages.common.zarr_nodes import group_at, read_array
from kinegait.stages.source.azure_mkv import AzureMkvReader
from kinegait.stages.source.frame_dir import FrameDirReader
from kinegait.stages.source.rosbag import RosbagReader
from pydantic import Field

from kinegait.stage import SourceStage, StageConfig, StageContext
from kinegait.store import StoreError, TrialStore

FormatName = Literal["auto", "frame-dir", "rosbag", "azure-mkv", "trial-store"]


class TrialStoreReader(RecordingReader):
    """The raw frames of a kinegait trial store, as a recording (replay, copies)."""

    format = "trial-store"

    def __init__(self, path: str | Path, block_frames: int = 32) -> None:
        super().__init__(path)
        try:
            self.store = TrialStore.open(self.path)
        except StoreError as exc:
            raise RecordingError(str(exc)) from exc
        if "frames" not in self.store.root:
            raise RecordingError(f"{self.path}: trial store has no frames/ group")
        self.block = max(1, block_frames)

    @classmethod
    def accepts(cls, path: str | Path) -> bool:
        return TrialStore.is_store(path)

    @cached_property
    def meta(self) -> RecordingMeta:
        return meta_from_store_info(self.store.info, self.format, str(self.path))

    def frames(self) -> Iterator[RawFrame]:
        root = self.store.root
        g = group_at(root, "frames")
        n = self.store.n_frames
        numbers: np.ndarray
        if RECORDING_GROUP in root and "frame_number" in group_at(root, RECORDING_GROUP):
            numbers = read_array(group_at(root, RECORDING_GROUP), "frame_number")
        else:
            # no recorded numbers (a simulated store, an old import): the timestamps' gaps tell
            # the dropped frames; consecutive numbers counted none (QA: 0 dropped for 2 gaps)
            numbers = frame_numbers_from_timestamps(read_array(g, "timestamp_us"), self.store.info.frame_rate_hz)
        if numbers.shape != (n,):
            raise RecordingError(f"{self.path}: recording/frame_number has {numbers.size} entries for {n} frames")
        try:
            # the store's FrameStacks: a damaged chunk is named with its frames (zarr's own decoding
            # raised a bare "error during blosc decompression: -1" through `kinegait import`)
            stored = self.store.read_frames(lazy=True)
        except StoreError as exc:
            raise RecordingError(str(exc)) from exc
        for a in range(0, n, self.block):
            b = min(n, a + self.block)
            try:
                ir, depth, ts = stored.ir[a:b], stored.depth[a:b], np.asarray(stored.timestamp_us[a:b])
            except StoreError as exc:
                raise RecordingError(str(exc)) from exc
            for i in range(b - a):
                yield RawFrame(number=int(numbers[a + i]), ir=ir[i], depth=depth[i], timestamp_us=int(ts[i]))


#: Readers tried by auto-detection, in order.
FORMATS: dict[str, type[RecordingReader]] = {
    "trial-store": TrialStoreReader,
    "frame-dir": FrameDirReader,
    "rosbag": RosbagReader,
    "azure-mkv": AzureMkvReader,
}


def detect_format(src: str | Path) -> str | None:
    """The format name of recording ``src``, or None when no reader accepts it; a path whose entries
    cannot be examined (permissions, I/O) is refused naming it (a reader's probe, such as
    ``Path.is_file`` on a file in a folder of another user, raised a bare PermissionError)."""
    for name, reader in FORMATS.items():
        try:
            if reader.accepts(src):
                return name
        except OSError as exc:
            raise RecordingError(f"{src}: cannot read it ({exc.strerror or exc}{': ' + exc.filename if exc.filename else ''}"
                                 "): check its permissions") from exc
    return None


def open_recording(src: str | Path, fmt: FormatName = "auto", **options: Any) -> RecordingReader:
    """A reader for ``src`` (format detected unless given); ``options`` go to that reader.

    Options a reader does not take are ignored, so one option set serves every format.
    """
    p = Path(src)
    name: str = fmt
    if fmt == "auto":
        found = detect_format(p)
        if found is None:
            if not p.exists():
                raise RecordingError(f"{p}: no such file or directory")
            if p.is_dir() and (p / "zarr.json").is_file():
                # a trial store whose zarr.json is cut or overwritten: the store's own reason, not "format"
                try:
                    TrialStore.open(p)
                except StoreError as exc:
                    raise RecordingError(f"{exc} (a damaged trial store: re-import it from its recording)") from exc
            if p.is_file() and p.stat().st_size == 0:  # an interrupted copy or recorder: say that, not "format"
                raise RecordingError(f"{p}: the file is empty (0 bytes; expected a recording: a frame directory, "
                                     "a ROS bag, an Azure Kinect .mkv or a trial store)")
            if p.is_dir() and not (p / "metadata.yaml").exists():
                data = sorted(q.name for q in p.iterdir() if q.suffix in (".db3", ".mcap"))
                if data:  # a ROS 2 bag copied without its index: "not a recognised recording" said nothing
                    raise RecordingError(f"{p}: a ROS 2 bag folder without metadata.yaml (it holds {data[0]}"
                                         f"{f' and {len(data) - 1} more' if len(data) > 1 else ''}): copy the bag's "
                                         "metadata.yaml too, or recreate it with `ros2 bag reindex`")
            motion = (" (a motion-capture file: run it with a pipeline whose source is 'mocap', such as "
                      "pipelines/mocap.yaml)") if p.suffix.lower() in (".c3d", ".trc", ".npz") else ""
            raise RecordingError(f"{p}: not a recognised recording (expected a frame directory with meta.json or "
                                 "calib_ir.yaml, a ROS .bag or ROS 2 bag folder, an Azure Kinect .mkv, or a trial "
                                 f"store){motion}")
        name = found
    if name not in FORMATS:
        raise RecordingError(f"unknown recording format {name!r}; expected one of {sorted(FORMATS)}")
    cls = FORMATS[name]
    keys: tuple[str, ...]
    if cls is RosbagReader:
        keys = ("base_topic", "depth_topic", "frame_rate_hz", "pair_tolerance_s", "mirrored", "camera_info_cx")
    elif cls is AzureMkvReader:
        keys = ("calibration",)
    else:
        keys = ()
    kw = {k: v for k, v in options.items() if k in keys and v is not None}
    return cls(p, **kw)


class RecordingSource(SourceStage):
    """Any recorded trial (frame directory, ROS 1/2 bag, Azure Kinect MKV, trial store), format auto-detected."""

    name = "recording"
    version = "1.2"  # 1.1: a bag's recording attributes count the pairs skipped in an earlier pair's frame slot;
    # 1.2: a frame directory's timestamps.csv starting below zero is shifted to start at 0 (frame-dir 2)

    class Config(StageConfig):
        format: FormatName = Field("auto", description="recording format; auto = detected from the input")
        unmirror: bool = Field(False, description="flip mirrored recordings back (cx -> W-1-cx); bool")
        base_topic: str = Field("/kinect2/sd", description="ROS bags: kinect2_bridge topic prefix")
        depth_topic: Literal["auto", "image_depth", "image_depth_rect"] = Field(
            "auto", description="ROS bags: depth topic; auto = image_depth, else image_depth_rect")
        camera_info_cx: Literal["as-published", "flip"] = Field(
            "as-published", description="ROS bags: 'flip' maps camera_info cx -> W-1-cx (device cx, flipped images)")
        calibration: str = Field("", description="Azure MKV: calibration.json path; empty = the attachment")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    @classmethod
    def accepts(cls, src: str) -> bool:
        return detect_format(src) is not None

    def reader(self, src: str) -> RecordingReader:
        c = self.config
        return open_recording(src, c.format, base_topic=c.base_topic, depth_topic=c.depth_topic,
                              camera_info_cx=c.camera_info_cx, calibration=c.calibration or None)

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        with self.reader(src) as r:
            write_recording(r, store, unmirror=self.config.unmirror)
            counts = reader_counts(r)
            if counts:
                store.group(RECORDING_GROUP).attrs.update(counts)


__all__ = ["FORMATS", "RecordingSource", "TrialStoreReader", "detect_format", "open_recording"]
