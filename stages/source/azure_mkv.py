"""Source: Azure Kinect recordings (k4arecorder ``.mkv``) read with PyAV.

Track layout (Azure-Kinect-Sensor-SDK src/record/sdk/record.cpp; kinect_v2.md section 3.5):
video tracks titled ``DEPTH`` and ``IR``, codec ``V_MS/VFW/FOURCC`` with FOURCC ``b16g``
(16-bit greyscale, big-endian; PyAV reports ``gray16be``), one packet per capture, pts in
microseconds relative to ``K4A_START_OFFSET_NS``; depth in mm (0 = invalid); the device
calibration as the attachment ``calibration.json``.

Timestamps: ``timestamp_us`` = pts + ``K4A_START_OFFSET_NS`` / 1000, i.e. the device
timestamp k4a reports for the capture. Device timestamps are unsigned: a negative start offset,
or a frame whose pts takes it below zero (pts below zero come from remuxers, not k4arecorder;
FFmpeg's demuxer gives a block before time 0 a pts guessed from the frame duration), is refused. Intrinsics: the depth camera's Brown-Conrady
parameters are stored normalised to the sensor's (binned) resolution; pixel values for the
recorded mode follow k4a's mode-specific conversion (transformation.c):
``cx = cx_n * R - 0.5 - crop_u``, ``cy = cy_n * R - 0.5 - crop_v``, ``fx = fx_n * R``,
``fy = fy_n * R`` with R the binned calibration resolution and crop the mode's crop offset.
The model is the rational Brown-Conrady (k1..k6, p1, p2); :class:`kinegait.trial.Intrinsics`
holds k1..k3, p1, p2 only, so the full 14 parameters are kept in ``recording/`` attributes
(``details.k4a_depth_intrinsics``).
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator, Sequence
from fractions import Fraction
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from kinegait.stages.common.recording import (
    RawFrame,
    RecordingError,
    RecordingMeta,
    RecordingReader,
    write_recording,
)
from pydantic import Field

from kinegait.stage import SourceStage, StageConfig, StageContext
from kinegait.store import TrialStore
from kinegait.trial import Intrinsics

EBML_MAGIC = b"\x1a\x45\xdf\xa3"
#: k4a depth modes: (binned calibration resolution, crop offset (u, v), output size (w, h)).
K4A_DEPTH_MODES: dict[str, tuple[int, tuple[int, int], tuple[int, int]]] = {
    "NFOV_2X2BINNED": (512, (96, 90), (320, 288)),
    "NFOV_UNBINNED": (1024, (192, 180), (640, 576)),
    "WFOV_2X2BINNED": (512, (0, 0), (512, 512)),
    "WFOV_UNBINNED": (1024, (0, 0), (1024, 1024)),
    "PASSIVE_IR": (1024, (0, 0), (1024, 1024)),
}
K4A_PARAM_NAMES = ("cx", "cy", "fx", "fy", "k1", "k2", "k3", "k4", "k5", "k6", "codx", "cody", "p2", "p1")
#: Nominal frame rate per mode when the track gives none (k4a: 30 Hz except WFOV unbinned 15 Hz max).
DEFAULT_RATE_HZ = 30.0


def _vint(data: bytes, pos: int, keep_marker: bool) -> tuple[int, int, bool]:
    """An EBML variable-length integer at ``pos``: (value, next position, all value bits set)."""
    first = data[pos]
    length = 1
    while length <= 8 and not first & (0x80 >> (length - 1)):
        length += 1
    if length > 8 or pos + length > len(data):
        raise ValueError("bad EBML variable-length integer")
    value = first if keep_marker else first & (0xFF >> length)
    for b in data[pos + 1:pos + length]:
        value = (value << 8) | b
    unknown = not keep_marker and value == (1 << (7 * length)) - 1
    return value, pos + length, unknown


def matroska_truncation(path: Path) -> str | None:
    """Why ``path`` is shorter than its Segment says (None when complete or the size is unknown).

    The Segment element's size is written when the recording is closed; a cut file ends
    before it (FFmpeg silently drops the incomplete tail, so this is checked separately).
    """
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(4096)
    try:
        eid, pos, _ = _vint(head, 0, True)
        esize, pos, _ = _vint(head, pos, False)
        pos += esize
        sid, pos, _ = _vint(head, pos, True)
        ssize, pos, unknown = _vint(head, pos, False)
    except (ValueError, IndexError):
        return "no EBML/Segment header"
    if eid != 0x1A45DFA3 or sid != 0x18538067:
        return "no EBML/Segment header"
    if not unknown and pos + ssize > size:
        return f"file has {size} bytes, its Matroska Segment ends at byte {pos + ssize}"
    return None


def depth_mode_for_size(width: int, height: int) -> str | None:
    for mode, (_res, _crop, size) in K4A_DEPTH_MODES.items():
        if size == (width, height) and mode != "PASSIVE_IR":
            return mode
    return None


def k4a_depth_intrinsics(calibration: dict[str, Any], mode: str, where: str) -> tuple[Intrinsics, dict[str, float]]:
    """Pixel intrinsics of the depth camera for ``mode`` from a k4a ``calibration.json`` document.

    Returns the :class:`Intrinsics` (k1..k3, p1, p2) and all 14 mode-specific parameters.
    """
    try:
        cams = calibration["CalibrationInformation"]["Cameras"]
        depth = next(c for c in cams if c.get("Purpose") == "CALIBRATION_CameraPurposeDepth")
        params = [float(v) for v in depth["Intrinsics"]["ModelParameters"]]
    except (KeyError, TypeError, StopIteration, ValueError) as exc:
        raise RecordingError(f"{where}: no depth camera (CALIBRATION_CameraPurposeDepth) with ModelParameters "
                             "in CalibrationInformation.Cameras") from exc
    if len(params) < 14:
        raise RecordingError(f"{where}: depth ModelParameters has {len(params)} values, expected 14")
    if mode not in K4A_DEPTH_MODES:
        raise RecordingError(f"{where}: unknown depth mode {mode!r}, expected one of {sorted(K4A_DEPTH_MODES)}")
    res, (crop_u, crop_v), _size = K4A_DEPTH_MODES[mode]
    p = dict(zip(K4A_PARAM_NAMES, params[:14], strict=True))
    p["cx"] = p["cx"] * res - 0.5 - crop_u
    p["cy"] = p["cy"] * res - 0.5 - crop_v
    p["fx"] = p["fx"] * res
    p["fy"] = p["fy"] * res
    k = Intrinsics(fx=p["fx"], fy=p["fy"], cx=p["cx"], cy=p["cy"], k1=p["k1"], k2=p["k2"], k3=p["k3"],
                   p1=p["p1"], p2=p["p2"])
    return k, p


class AzureMkvReader(RecordingReader):
    """DEPTH + IR tracks of a k4arecorder MKV."""

    format = "azure-mkv"

    def __init__(self, path: str | Path, *, calibration: str | Path | None = None) -> None:
        super().__init__(path)
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such file")
        self.calibration_file = Path(calibration) if calibration else None
        self._container: Any = None
        self.unpaired = 0

    @classmethod
    def accepts(cls, path: str | Path) -> bool:
        p = Path(path)
        if not (p.is_file() and p.suffix.lower() == ".mkv"):
            return False
        try:
            with p.open("rb") as f:
                return f.read(4) == EBML_MAGIC
        except OSError:  # an .mkv that cannot be read: the reader says why (detection raised a bare PermissionError)
            return True

    def _open(self) -> Any:
        import av

        if self._container is None:
            try:
                why = matroska_truncation(self.path)
            except OSError as exc:
                raise RecordingError(f"{self.path}: cannot read: {exc}") from exc
            if why is not None:
                raise RecordingError(f"{self.path}: truncated or not Matroska: {why}")
            try:
                self._container = av.open(str(self.path))
            except (av.FFmpegError, OSError) as exc:
                raise RecordingError(f"{self.path}: cannot open as Matroska: {exc}") from exc
        return self._container

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
            self._container = None

    @cached_property
    def streams(self) -> dict[str, Any]:
        c = self._open()
        out: dict[str, Any] = {}
        for s in c.streams.video:
            title = str(s.metadata.get("title", "")).upper()
            if title in ("DEPTH", "IR"):
                fmt = s.codec_context.pix_fmt
                tag = s.codec_context.codec_tag
                if fmt not in ("gray16be", "gray16le"):
                    raise RecordingError(f"{self.path}: track {title} is {tag or s.codec_context.name}/{fmt}, "
                                         "expected 16-bit greyscale (b16g)")
                out[title] = s
        missing = [t for t in ("DEPTH", "IR") if t not in out]
        if missing:
            titles = [s.metadata.get("title") for s in c.streams.video]
            raise RecordingError(f"{self.path}: no {' and '.join(missing)} track (video tracks: {titles}); "
                                 "record with a depth mode that has active IR")
        return out

    def _calibration(self) -> tuple[dict[str, Any], str]:
        if self.calibration_file is not None:
            where = str(self.calibration_file)
            try:
                return json.loads(self.calibration_file.read_text()), where
            except (OSError, ValueError) as exc:
                raise RecordingError(f"{where}: cannot read calibration JSON: {exc}") from exc
        c = self._open()
        for s in c.streams:
            if s.type == "attachment" and str(getattr(s, "name", "")) == "calibration.json":
                where = f"{self.path}: attachment calibration.json"
                try:
                    return json.loads(bytes(s.data).decode("utf-8")), where
                except (UnicodeDecodeError, ValueError) as exc:
                    raise RecordingError(f"{where}: not valid JSON: {exc}") from exc
        raise RecordingError(f"{self.path}: no calibration.json attachment (give the calibration file explicitly)")

    @cached_property
    def meta(self) -> RecordingMeta:
        c = self._open()
        st = self.streams
        d = st["DEPTH"]
        w, h = int(d.codec_context.width), int(d.codec_context.height)
        iw, ih = int(st["IR"].codec_context.width), int(st["IR"].codec_context.height)
        if (iw, ih) != (w, h):
            raise RecordingError(f"{self.path}: IR track is {iw}x{ih}, DEPTH track {w}x{h}; expected equal sizes")
        mode = str(d.metadata.get("K4A_DEPTH_MODE") or c.metadata.get("K4A_DEPTH_MODE") or "")
        mode = mode or (depth_mode_for_size(w, h) or "")
        calib, where = self._calibration()
        k, params = k4a_depth_intrinsics(calib, mode, where)
        expected = K4A_DEPTH_MODES[mode][2]
        if expected != (w, h):
            raise RecordingError(f"{self.path}: depth mode {mode} is {expected[0]}x{expected[1]}, but the DEPTH "
                                 f"track is {w}x{h}")
        rate = float(d.average_rate or d.guessed_rate or DEFAULT_RATE_HZ)
        details = {"depth_mode": mode, "ir_mode": st["IR"].metadata.get("K4A_IR_MODE"),
                   "serial": c.metadata.get("K4A_DEVICE_SERIAL_NUMBER"), "start_offset_us": self.start_offset_us,
                   "k4a_depth_intrinsics": params, "calibration": where,
                   "note": "rational k4..k6 are not in TrialInfo.intrinsics (k1..k3, p1, p2 only)"}
        return RecordingMeta(format=self.format, path=str(self.path), width=w, height=h, frame_rate_hz=rate,
                             depth_unit_mm=1.0, mirrored=False, intrinsics=k, sensor="azure-kinect", details=details,
                             sources={"intrinsics": where})

    @cached_property
    def start_offset_us(self) -> int:
        raw = self._open().metadata.get("K4A_START_OFFSET_NS", "0")
        try:
            offset_ns = int(raw)
        except ValueError as exc:
            raise RecordingError(f"{self.path}: tag K4A_START_OFFSET_NS is {raw!r}, expected integer ns") from exc
        if offset_ns < 0:  # a device timestamp (k4a: unsigned, from the device's start): the frames were stored negative
            raise RecordingError(f"{self.path}: tag K4A_START_OFFSET_NS is {raw}, expected a device timestamp >= 0 ns "
                                 "(a damaged or hand-edited tag?)")
        return offset_ns // 1000

    def _packets(self) -> Iterator[tuple[str, int, np.ndarray]]:
        st = self.streams
        meta = self.meta
        w, h = meta.width, meta.height
        by_index = {s.index: title for title, s in st.items()}
        dtypes = {t: np.dtype(">u2" if s.codec_context.pix_fmt == "gray16be" else "<u2") for t, s in st.items()}
        counts = {"DEPTH": 0, "IR": 0}
        last_us: dict[str, int] = {}
        import av

        try:
            for pkt in self._open().demux(st["DEPTH"], st["IR"]):
                if pkt.size == 0 or pkt.pts is None:
                    continue  # flush packets
                title = by_index[pkt.stream.index]
                where = f"{self.path}: {title} frame {counts[title]} (pts {pkt.pts})"
                counts[title] += 1
                if pkt.size != w * h * 2:
                    raise RecordingError(f"{where}: {pkt.size} bytes, expected {w * h * 2} ({w}x{h} x 16 bit); "
                                         "truncated or damaged file")
                us = round(float(pkt.pts * pkt.time_base) * 1e6)
                if title in last_us and us <= last_us[title]:
                    # a second frame of one track at one time replaced the first before pairing: that
                    # frame's IR went with the next frame's depth, without a word
                    raise RecordingError(f"{where}: at {us} us, {'the same time as' if us == last_us[title] else 'before'}"
                                         f" the track's previous frame ({last_us[title]} us); expected increasing "
                                         "timestamps")
                last_us[title] = us
                img = np.frombuffer(bytes(pkt), dtype=dtypes[title]).reshape(h, w).astype(np.uint16)
                yield title, us, img
        except av.FFmpegError as exc:
            raise RecordingError(f"{self.path}: damaged Matroska data after {counts} frames: {exc}") from exc

    def frames(self) -> Iterator[RawFrame]:
        meta = self.meta
        period = 1e6 / meta.frame_rate_hz
        pending: dict[str, dict[int, np.ndarray]] = {"DEPTH": {}, "IR": {}}
        first: int | None = None
        last_number: int | None = None
        self.unpaired = 0
        for title, us, img in self._packets():
            other = "IR" if title == "DEPTH" else "DEPTH"
            if us not in pending[other]:
                pending[title][us] = img
                continue
            o = pending[other].pop(us)
            # Anything older than this capture will never be paired (tracks are interleaved by time).
            for t in ("DEPTH", "IR"):
                for old in [s for s in pending[t] if s < us]:
                    pending[t].pop(old)
                    self.unpaired += 1
            ir, depth = (img, o) if title == "IR" else (o, img)
            first = us if first is None else first
            number = round((us - first) / period)
            if last_number is not None and number <= last_number:
                number = last_number + 1
            if us + self.start_offset_us < 0:
                raise RecordingError(f"{self.path}: frame {number} (pts {us} us): device time "
                                     f"{us + self.start_offset_us} us with K4A_START_OFFSET_NS "
                                     f"{self.start_offset_us * 1000}, expected >= 0 (device timestamps are unsigned; "
                                     "a remuxed file?)")
            last_number = number
            yield RawFrame(number=number, ir=ir, depth=depth, timestamp_us=us + self.start_offset_us)
        self.unpaired += len(pending["DEPTH"]) + len(pending["IR"])


def write_azure_mkv(path: str | Path, ir: np.ndarray, depth: np.ndarray, timestamp_us: Sequence[int] | np.ndarray,
                    *, calibration: dict[str, Any] | None, depth_mode: str = "WFOV_2X2BINNED",
                    start_offset_ns: int = 0, frame_rate_hz: float = 30.0) -> Path:
    """Write a k4arecorder-like MKV with PyAV (tests): DEPTH and IR b16g tracks, calibration attachment.

    FFmpeg's Matroska muxer refuses ``b16g`` (it writes raw 16-bit video only as VFW RGB555),
    so the tracks are written as VFW raw video and the two BITMAPINFOHEADERs are then patched
    in place to ``b16g`` with a positive (top-down, as k4a writes it) height; the byte count is
    unchanged, so the EBML structure stays valid. The muxer's time base is 1 ms (k4a: 1 us),
    so ``timestamp_us`` must be whole milliseconds.
    """
    import av

    path = Path(path)
    n, h, w = ir.shape
    ts = np.asarray(timestamp_us, dtype=np.int64)
    if np.any(ts % 1000):
        raise ValueError("timestamps must be whole milliseconds (Matroska muxer time base)")
    tb = Fraction(1, 1000)
    with av.open(str(path), "w", format="matroska", options={"allow_raw_vfw": "1"}) as oc:
        oc.metadata["K4A_START_OFFSET_NS"] = str(int(start_offset_ns))
        oc.metadata["K4A_DEPTH_MODE"] = depth_mode
        streams = {}
        for title in ("DEPTH", "IR"):
            s = oc.add_stream("rawvideo", rate=Fraction(frame_rate_hz).limit_denominator(1000))
            s.width, s.height, s.pix_fmt = w, h, "gray16be"
            # Without a fine codec time base, the encoder would re-time frames on the 1/rate grid.
            s.codec_context.time_base = tb
            s.time_base = tb
            s.metadata["title"] = title
            s.metadata["K4A_DEPTH_MODE" if title == "DEPTH" else "K4A_IR_MODE"] = (
                depth_mode if title == "DEPTH" else "ACTIVE")
            streams[title] = s
        if calibration is not None:
            oc.add_attachment(name="calibration.json", mimetype="application/octet-stream",
                              data=json.dumps(calibration).encode())
        for i in range(n):
            for title, arr in (("DEPTH", depth[i]), ("IR", ir[i])):
                f = av.VideoFrame.from_ndarray(np.ascontiguousarray(arr, dtype=np.uint16), format="gray16be")
                f.pts = int(ts[i] // 1000)
                f.time_base = tb
                for p in streams[title].encode(f):
                    oc.mux(p)
        for s in streams.values():
            for p in s.encode():
                oc.mux(p)
    data = bytearray(path.read_bytes())
    pat = struct.pack("<IiiHHI", 40, w, -h, 1, 16, 0)
    fixed = struct.pack("<IiiHH", 40, w, h, 1, 16) + b"b16g"
    hits = 0
    i = data.find(pat)
    while i >= 0:
        data[i:i + len(fixed)] = fixed
        hits += 1
        i = data.find(pat, i + 1)
    if hits != 2:
        raise RuntimeError(f"{path}: expected 2 BITMAPINFOHEADERs to patch, found {hits}")
    path.write_bytes(bytes(data))
    return path


class AzureMkvSource(SourceStage):
    """Read DEPTH + IR (b16g), timestamps and the calibration attachment of an Azure Kinect MKV."""

    name = "azure-mkv"
    version = "1"

    class Config(StageConfig):
        calibration: str = Field("", description="calibration.json path; empty = the MKV's attachment")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    @classmethod
    def accepts(cls, src: str) -> bool:
        return AzureMkvReader.accepts(src)

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        with AzureMkvReader(src, calibration=self.config.calibration or None) as r:
            write_recording(r, store)
            store.group("recording").attrs["unpaired_frames"] = r.unpaired


__all__ = ["AzureMkvReader", "AzureMkvSource", "k4a_depth_intrinsics", "write_azure_mkv"]
