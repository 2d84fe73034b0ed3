"""Source: a directory of 16-bit PNG frame pairs (kinegait frame directory, iai_kinect2 dumps).

Layout (see issue 3, part 2)::

    meta.json        sensor, width, height, frame_rate_hz, depth_unit_mm, mirrored,
                     intrinsics {fx, fy, cx, cy, k1, k2, k3, p1, p2},
                     optional floor_corners_camera_m (4x3, camera frame X right, Y down, Z forward, m)
    timestamps.csv   header ``frame,timestamp_us``; one row per frame number
    NNNNNN_ir.png    16-bit single-channel IR, counts (4 to 6 digit frame numbers)
    NNNNNN_depth.png 16-bit single-channel depth, ``depth_unit_mm`` per count, 0 = invalid
    calib_ir.yaml    optional iai_kinect2 calibration (OpenCV FileStorage: ``cameraMatrix``,
                     ``distortionCoefficients`` [k1, k2, p1, p2, k3]); used when meta.json has no
                     intrinsics

The iai_kinect2 calibration dumps (``0000_ir.png``, ``0000_depth.png``, ``calib_ir.yaml``, no
meta.json) are read too: size from the first image, 30 Hz, not mirrored (kinect2_bridge flips
its images), timestamps derived from the frame numbers when ``timestamps.csv`` is absent.
Missing frame numbers are dropped frames (recorded in ``recording/``), not errors. A
``timestamps.csv`` whose clock starts below zero (times relative to a sync event) is shifted so
the first frame is at 0; the shift is ``recording/details.timestamp_shift_us``.
"""

from __future__ import annotations

import csv
import difflib
import io
import itertools
import json
import math
import os
import re
import shutil
import uuid
from collections.abc import Iterator, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from kinegait.stages.common.recording import (
    RawFrame,
    RecordingError,
    RecordingMeta,
    RecordingReader,
    check_frame_array,
    write_recording,
)
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from kinegait.stage import SourceStage, StageConfig, StageContext
from kinegait.store import TrialStore
from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, Intrinsics

FRAME_RE = re.compile(r"^(\d{4,6})_(ir|depth)\.png$")
META_NAME = "meta.json"
TIMESTAMPS_NAME = "timestamps.csv"
CALIB_NAME = "calib_ir.yaml"


class FrameDirMeta(BaseModel):
    """The ``meta.json`` of a frame directory."""

    # allow_inf_nan=False: JSON's Infinity passed gt=0 (a store at "inf Hz" failed in identify)
    model_config = ConfigDict(extra="allow", allow_inf_nan=False)
    sensor: str = "kinect-v2"
    width: int = Field(512, gt=0, description="image width, px")
    height: int = Field(424, gt=0, description="image height, px")
    frame_rate_hz: float = Field(30.0, gt=0, description="nominal frame rate, Hz")
    depth_unit_mm: float = Field(1.0, gt=0, description="mm per depth count")
    mirrored: bool = Field(False, description="images horizontally flipped (libfreenect2 raw)")
    intrinsics: Intrinsics | None = None
    floor_corners_camera_m: list[list[float]] | None = None


def read_calib_ir_yaml(path: Path) -> Intrinsics:
    """Intrinsics from an iai_kinect2 ``calib_ir.yaml`` (OpenCV FileStorage YAML)."""
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    if path.stat().st_size == 0:  # OpenCV says only "buf"
        raise RecordingError(f"{path}: the file is empty (0 bytes; expected an OpenCV FileStorage YAML file with "
                             "'cameraMatrix' and 'distortionCoefficients')")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:
        # OpenCV's parser error reaches Python as a SystemError wrapping the cv2.error
        cause = exc.__cause__ or exc.__context__ or exc
        # its func reads "FILE(LINE): what"; err is the parser's routine ("parseValue")
        found = re.search(r"\((\d+)\): (.+)$", str(getattr(cause, "func", "")).strip())
        detail = f"line {found[1]}: {found[2]}" if found else str(getattr(cause, "err", "") or cause).strip()
        raise RecordingError(f"{path}: not an OpenCV FileStorage YAML file ({detail}); expected 'cameraMatrix' and "
                             "'distortionCoefficients'") from exc
    try:
        if not fs.isOpened():
            raise RecordingError(f"{path}: cannot open as OpenCV FileStorage")
        km = fs.getNode("cameraMatrix").mat()
        dm = fs.getNode("distortionCoefficients").mat()
    finally:
        fs.release()
    if km is None or np.asarray(km).shape != (3, 3):
        raise RecordingError(f"{path}: expected a 3x3 'cameraMatrix'")
    d = np.zeros(5) if dm is None else np.asarray(dm, dtype=float).reshape(-1)
    if d.size < 4:
        raise RecordingError(f"{path}: 'distortionCoefficients' has {d.size} values, expected 5 [k1, k2, p1, p2, k3]")
    d = np.concatenate([d, np.zeros(max(0, 5 - d.size))])
    return Intrinsics(fx=float(km[0, 0]), fy=float(km[1, 1]), cx=float(km[0, 2]), cy=float(km[1, 2]),
                      k1=float(d[0]), k2=float(d[1]), p1=float(d[2]), p2=float(d[3]), k3=float(d[4]))


def write_calib_ir_yaml(path: str | Path, k: Intrinsics) -> Path:
    """Write ``k`` as an iai_kinect2-style ``calib_ir.yaml`` (tests, conversions)."""
    path = Path(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("cameraMatrix", np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]], dtype=np.float64))
    fs.write("distortionCoefficients", np.array([[k.k1, k.k2, k.p1, k.p2, k.k3]], dtype=np.float64))
    fs.release()
    return path


def scan_frame_files(directory: Path) -> tuple[list[int], dict[int, Path], dict[int, Path]]:
    """Frame numbers with both images, and the IR and depth file of each; mismatches are errors."""
    ir: dict[int, Path] = {}
    depth: dict[int, Path] = {}
    try:
        entries = list(os.scandir(directory))
    except OSError as exc:  # a folder that cannot be listed: was a bare PermissionError
        raise RecordingError(f"{directory}: cannot list the frame files: {exc}") from exc
    for entry in entries:
        m = FRAME_RE.match(entry.name)
        if not m:
            continue
        n = int(m.group(1))
        table = ir if m.group(2) == "ir" else depth
        if n in table:
            raise RecordingError(f"{directory / entry.name}: frame {n} also given as {table[n].name}")
        table[n] = Path(entry.path)
    if not ir and not depth:
        raise RecordingError(f"{directory}: no NNNNNN_ir.png / NNNNNN_depth.png frame files")
    only_ir = sorted(set(ir) - set(depth))
    only_depth = sorted(set(depth) - set(ir))
    if only_ir:
        missing = directory / ir[only_ir[0]].name.replace("_ir.png", "_depth.png")
        raise RecordingError(f"{missing}: missing; IR and depth frame sets differ ({len(only_ir)} IR frames without "
                             f"depth, first {ir[only_ir[0]].name})")
    if only_depth:
        missing = directory / depth[only_depth[0]].name.replace("_depth.png", "_ir.png")
        raise RecordingError(f"{missing}: missing; IR and depth frame sets differ ({len(only_depth)} depth frames "
                             f"without IR, first {depth[only_depth[0]].name})")
    return sorted(ir), ir, depth


#: The int64 range of ``frames/timestamp_us``.
_TS_RANGE_US = (-(2**63), 2**63 - 1)


def read_timestamps_csv(path: Path) -> dict[int, int]:
    """``frame -> timestamp_us`` from ``timestamps.csv`` (header ``frame,timestamp_us``)."""
    out: dict[int, int] = {}
    lines: dict[int, int] = {}  # frame -> its line, for the order check's message
    if path.is_dir():  # was skipped as absent: the timestamps were derived from the frame numbers unsaid
        raise RecordingError(f"{path}: is a folder, expected a CSV file 'frame,timestamp_us'")
    try:
        text = path.read_text(encoding="utf-8-sig")  # a spreadsheet's "CSV UTF-8" starts with a byte-order mark
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise RecordingError(f"{path}: not a text CSV file: {exc}") from exc
    # a file cut inside its last row reads as a short number there ("9,129"), not as an error
    cut = "" if not text or text.endswith(("\n", "\r")) else " (the file ends inside this line: truncated?)"
    n_lines = len(text.splitlines())
    fractional: str | None = None  # the first value with a fraction: seconds given for microseconds?
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, None)
        if header is None or [h.strip() for h in header[:2]] != ["frame", "timestamp_us"]:
            raise RecordingError(f"{path}: line 1: expected the header 'frame,timestamp_us', got {header!r}")
        for row in reader:
            line = reader.line_num
            if not row or not "".join(row).strip():
                continue
            at_end = cut if line == n_lines else ""
            try:
                n = int(row[0])
                try:
                    ts = int(row[1])
                except ValueError:
                    value = float(row[1])
                    ts = int(value)  # OverflowError for inf, ValueError for nan
                    if value != ts and fractional is None:
                        fractional = row[1].strip()
            except (ValueError, IndexError, OverflowError) as exc:
                raise RecordingError(f"{path}: line {line}: expected 'frame,timestamp_us' integers, "
                                     f"got {row!r}{at_end}") from exc
            if not _TS_RANGE_US[0] <= ts <= _TS_RANGE_US[1]:
                # was an OverflowError when the store's int64 timestamps were written
                raise RecordingError(f"{path}: line {line}: timestamp {row[1].strip()} us is out of range (expected "
                                     f"microseconds within +-{_TS_RANGE_US[1]}){at_end}")
            if n in out:
                raise RecordingError(f"{path}: line {line}: frame {n} listed twice")
            out[n] = ts
            lines[n] = line
    except csv.Error as exc:  # a cell beyond the csv module's field limit (a binary file): was a bare csv.Error
        raise RecordingError(f"{path}: line {reader.line_num}: not a CSV row: {exc}") from exc
    numbers = sorted(out)
    for prev, n in itertools.pairwise(numbers):
        # two frames at one time give zero time steps (infinite speeds downstream)
        if out[n] <= out[prev]:
            hint = (f"; the file has fractional values such as {fractional!r}: expected whole microseconds, not "
                    "seconds") if fractional is not None else ""
            raise RecordingError(f"{path}: line {lines[n]}: frame {n} at {out[n]} us is not after frame {prev} "
                                 f"(line {lines[prev]}, {out[prev]} us); expected timestamps increasing with the "
                                 f"frame number{hint}{cut if lines[n] == n_lines else ''}")
    return out


def read_png16(path: Path) -> np.ndarray:
    """A 16-bit single-channel PNG as a uint16 array; errors name the file."""
    if path.is_dir():  # a frame name taken by a folder was reported as "no such file"
        raise RecordingError(f"{path}: is a folder, expected a 16-bit single-channel PNG")
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:  # an unreadable frame (permissions) was a bare PermissionError traceback
        raise RecordingError(f"{path}: cannot read: {exc}") from exc
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise RecordingError(f"{path}: unreadable (not a PNG, or truncated)")
    if img.dtype != np.uint16:
        raise RecordingError(f"{path}: {img.dtype.itemsize * 8}-bit image, expected a 16-bit single-channel PNG")
    if img.ndim != 2:
        raise RecordingError(f"{path}: {img.shape[2]}-channel image, expected a 16-bit single-channel PNG")
    return img


class FrameDirReader(RecordingReader):
    """Reads a frame directory (see the module docstring)."""

    format = "frame-dir"

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        if not self.path.is_dir():
            raise RecordingError(f"{self.path}: not a directory")
        self.numbers, self._ir, self._depth = scan_frame_files(self.path)

    @classmethod
    def accepts(cls, path: str | Path) -> bool:
        p = Path(path)
        if not p.is_dir():
            return False
        if not ((p / META_NAME).is_file() or (p / CALIB_NAME).is_file()):
            return False
        try:
            return any(FRAME_RE.match(e.name) for e in os.scandir(p))
        except OSError:  # a frame directory that cannot be listed: the reader says why
            return True

    @cached_property
    def meta(self) -> RecordingMeta:
        meta_file = self.path / META_NAME
        calib = self.path / CALIB_NAME
        details: dict[str, Any] = {}
        if meta_file.exists() and not meta_file.is_file():  # was read as absent: 30 Hz, 1 mm and unmirrored unsaid
            raise RecordingError(f"{meta_file}: is a folder, expected the frame directory's JSON file")
        if meta_file.is_file():
            try:
                raw = json.loads(meta_file.read_text())
            except (OSError, UnicodeDecodeError, ValueError) as exc:
                raise RecordingError(f"{meta_file}: not valid JSON: {exc}") from exc
            if not isinstance(raw, dict):
                raise RecordingError(f"{meta_file}: expected a JSON object")
            fields = list(FrameDirMeta.model_fields)
            for key in raw:
                # other keys are kept as details, but a misspelt field would silently take its default;
                # a field's name plus a suffix (sensor_id, intrinsics_ir, height_px) is a detail, not a typo
                if key in fields or any(str(key).startswith(f"{f}_") for f in fields):
                    continue
                near = difflib.get_close_matches(str(key), fields, n=1, cutoff=0.8)
                if near:
                    raise RecordingError(f"{meta_file}: field {key!r}: did you mean {near[0]!r}? (fields other than "
                                         f"{', '.join(fields)} are kept as details: give such a "
                                         "field a distinct name)")
            try:
                m = FrameDirMeta.model_validate(raw)
            except ValidationError as exc:
                bad = exc.errors()[0]
                loc = ".".join(str(x) for x in bad["loc"])
                raise RecordingError(f"{meta_file}: field {loc!r}: {bad['msg']}") from exc
            if m.floor_corners_camera_m is not None and np.shape(m.floor_corners_camera_m) != (4, 3):
                raise RecordingError(f"{meta_file}: 'floor_corners_camera_m' has shape "
                                     f"{np.shape(m.floor_corners_camera_m)}, expected 4x3 (metres)")
            details["meta"] = META_NAME
        else:
            first = read_png16(self._ir[self.numbers[0]])
            m = FrameDirMeta(width=first.shape[1], height=first.shape[0])
            details["meta"] = "defaults (no meta.json): 30 Hz, 1 mm, not mirrored"
        k = m.intrinsics
        if k is not None:
            details["intrinsics"] = META_NAME
        elif calib.is_file():
            k = read_calib_ir_yaml(calib)
            details["intrinsics"] = CALIB_NAME
            focal_ok = all(math.isfinite(f) and f > 0 for f in (k.fx, k.fy))  # else check_meta names the focal length
            for key, v, size, side in (("cx", k.cx, m.width, "wide"), ("cy", k.cy, m.height, "high")):
                if focal_ok and math.isfinite(v) and not 0 <= v <= size:
                    # iai_kinect2 writes calib_color.yaml (1920 x 1080) beside calib_ir.yaml: a copy of the one for
                    # the other gave every pixel a wrong ray, and the run went on to wrong figures
                    raise RecordingError(f"{calib}: principal point {key} = {v:g} px lies outside the {size} px {side} "
                                         "IR image, expected a point inside it (the colour camera's calibration, "
                                         "calib_color.yaml, copied as calib_ir.yaml?)")
        else:
            raise RecordingError(f"{meta_file}: no 'intrinsics' and no {CALIB_NAME} in {self.path}")
        if self.timestamp_shift_us:
            details["timestamp_shift_us"] = self.timestamp_shift_us
            details["timestamps"] = (f"{TIMESTAMPS_NAME} starts at {-self.timestamp_shift_us} us, below zero: every "
                                     f"timestamp shifted by +{self.timestamp_shift_us} us, first frame at 0")
        given = str(meta_file) if meta_file.is_file() else str(self.path)
        sources = {"*": given, "intrinsics": given if details["intrinsics"] == META_NAME else str(calib)}
        return RecordingMeta(format=self.format, path=str(self.path), width=m.width, height=m.height,
                             frame_rate_hz=m.frame_rate_hz, depth_unit_mm=m.depth_unit_mm, mirrored=m.mirrored,
                             intrinsics=k, sensor=m.sensor, floor_corners_camera_m=m.floor_corners_camera_m,
                             details=details, sources=sources)

    @cached_property
    def _csv_timestamps_us(self) -> dict[int, int] | None:
        """``timestamps.csv`` as written (checked), None when the directory has none."""
        ts_file = self.path / TIMESTAMPS_NAME
        if not ts_file.exists():
            return None
        ts = read_timestamps_csv(ts_file)
        missing = [n for n in self.numbers if n not in ts]
        if missing:
            raise RecordingError(f"{ts_file}: no timestamp for frame {missing[0]} ({self._ir[missing[0]].name}); "
                                 f"{len(missing)} frames without a row")
        return ts

    @cached_property
    def timestamp_shift_us(self) -> int:
        """Added to every ``timestamps.csv`` value so the first frame is at 0 when the file's clock starts
        below zero (a clock relative to a sync or trigger event, or a 32-bit tick counter written signed);
        0 otherwise. Recorded as ``recording/details.timestamp_shift_us``."""
        ts = self._csv_timestamps_us
        first = ts[self.numbers[0]] if ts is not None else 0  # timestamps increase with the frame number
        shift = -first if first < 0 else 0
        if ts is not None and ts[self.numbers[-1]] + shift > _TS_RANGE_US[1]:
            # the store's int64 microseconds: was a bare OverflowError when the frames were written
            raise RecordingError(f"{self.path / TIMESTAMPS_NAME}: the timestamps run from {first} to "
                                 f"{ts[self.numbers[-1]]} us (frames {self.numbers[0]} and {self.numbers[-1]}), a span "
                                 f"longer than a recording can be (at most {_TS_RANGE_US[1]} us from its first frame)")
        return shift

    @cached_property
    def timestamps_us(self) -> dict[int, int]:
        """``frame -> timestamp_us``: ``timestamps.csv`` (shifted by :attr:`timestamp_shift_us`), else from the
        frame numbers at the nominal rate."""
        ts = self._csv_timestamps_us
        if ts is not None:
            shift = self.timestamp_shift_us
            return {n: t + shift for n, t in ts.items()} if shift else ts
        rate = self.meta.frame_rate_hz
        return {n: round(n * 1e6 / rate) for n in self.numbers}

    def frames(self) -> Iterator[RawFrame]:
        meta = self.meta
        ts = self.timestamps_us
        for n in self.numbers:
            ir_path, depth_path = self._ir[n], self._depth[n]
            ir = check_frame_array(read_png16(ir_path), "IR image", str(ir_path), meta.height, meta.width)
            depth = check_frame_array(read_png16(depth_path), "depth image", str(depth_path), meta.height, meta.width)
            yield RawFrame(number=n, ir=ir, depth=depth, timestamp_us=ts[n])


def write_frame_dir(path: str | Path, ir: np.ndarray, depth: np.ndarray, timestamp_us: Sequence[int] | np.ndarray,
                    *, intrinsics: Intrinsics = KINECT_V2_DEFAULT_INTRINSICS, mirrored: bool = False,
                    frame_rate_hz: float = 30.0, depth_unit_mm: float = 1.0, sensor: str = "kinect-v2",
                    frame_numbers: Sequence[int] | np.ndarray | None = None, digits: int = 6,
                    floor_corners_camera_m: list[list[float]] | None = None, png_compression: int = 3,
                    write_meta: bool = True, write_timestamps: bool = True, overwrite: bool = False) -> Path:
    """Write frames (T x H x W uint16 IR and depth) as a frame directory; returns its path.

    ``frame_numbers`` (default 0..T-1) may skip numbers to represent dropped frames. The
    directory is written under a temporary name and renamed when complete.
    """
    path = Path(path)
    ir = np.asarray(ir)
    depth = np.asarray(depth)
    ts = np.asarray(timestamp_us, dtype=np.int64).reshape(-1)
    if ir.dtype != np.uint16 or depth.dtype != np.uint16 or ir.shape != depth.shape or ir.ndim != 3:
        raise ValueError(f"expected equal T x H x W uint16 stacks, got ir {ir.dtype}{ir.shape}, "
                         f"depth {depth.dtype}{depth.shape}")
    numbers = np.arange(ir.shape[0]) if frame_numbers is None else np.asarray(frame_numbers, dtype=np.int64)
    if numbers.shape != (ir.shape[0],) or ts.shape != (ir.shape[0],):
        raise ValueError("need one frame number and one timestamp per frame")
    if not 4 <= digits <= 6:
        raise ValueError("digits must be 4..6 (iai_kinect2 uses 4)")
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path}: already exists")
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        for i, n in enumerate(numbers):
            stem = f"{int(n):0{digits}d}"
            for kind, arr in (("ir", ir[i]), ("depth", depth[i])):
                ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr), params)
                if not ok:
                    raise RecordingError(f"{tmp / f'{stem}_{kind}.png'}: PNG encoding failed")
                buf.tofile(tmp / f"{stem}_{kind}.png")
        if write_meta:
            meta = {"sensor": sensor, "width": int(ir.shape[2]), "height": int(ir.shape[1]),
                    "frame_rate_hz": float(frame_rate_hz), "depth_unit_mm": float(depth_unit_mm),
                    "mirrored": bool(mirrored), "intrinsics": intrinsics.model_dump()}
            if floor_corners_camera_m is not None:
                meta["floor_corners_camera_m"] = [[float(v) for v in c] for c in floor_corners_camera_m]
            (tmp / META_NAME).write_text(json.dumps(meta, indent=2))
        if write_timestamps:
            with (tmp / TIMESTAMPS_NAME).open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["frame", "timestamp_us"])
                w.writerows([int(n), int(t)] for n, t in zip(numbers, ts, strict=True))
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


class FrameDirSource(SourceStage):
    """Read a directory of 16-bit IR/depth PNG pairs with meta.json / timestamps.csv (or iai_kinect2 dumps)."""

    name = "frame-dir"
    version = "2"  # 2: a timestamps.csv starting below zero is shifted to start at 0 (was stored negative)

    class Config(StageConfig):
        unmirror: bool = Field(False, description="flip mirrored recordings back (cx -> W-1-cx); bool")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    @classmethod
    def accepts(cls, src: str) -> bool:
        return FrameDirReader.accepts(src)

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        write_recording(FrameDirReader(src), store, unmirror=self.config.unmirror)


__all__ = ["FrameDirReader", "FrameDirSource", "read_calib_ir_yaml", "write_calib_ir_yaml", "write_frame_dir"]
