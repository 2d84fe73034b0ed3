"""Source: ROS 1 / ROS 2 bags of iai_kinect2's kinect2_bridge, read with the pure-Python ``rosbags``.

Topics (base ``/kinect2/sd``, see kinect_v2.md section 3.2): ``image_ir``, ``image_depth`` or
``image_depth_rect`` and ``camera_info``; each image topic raw (``sensor_msgs/Image``,
``16UC1``/``mono16``, or ``32FC1`` in metres) or compressed (``sensor_msgs/CompressedImage`` on
``<topic>/compressed`` or ``<topic>/compressedDepth``). Payload flavours:

* the bridge's own ``"16UC1; png compressed"`` / ``"16UC1; tiff compressed"``: plain PNG/TIFF bytes;
* ROS ``compressed_depth_image_transport`` (``"16UC1; compressedDepth png"``): a 12-byte
  ConfigHeader (int32 format, float32 depthQuantA, depthQuantB) before the PNG; for 16UC1 the
  PNG holds mm, for 32FC1 quantised inverse depth, ``z = depthQuantA / (q - depthQuantB)`` m
  (image_transport_plugins, compressed_depth_image_transport/src/codec.cpp); with
  ``"16UC1; compressedDepth rvl"`` the header is followed by uint32 width, height and an RVL
  stream (Wilson 2017), decoded by :func:`rvl_decode`.

IR and depth of one frame share their header stamp (kinect2_bridge createHeader; its README
recommends the ExactTime policy), so frames are paired by exact stamp (or within
``pair_tolerance_s``). Timestamps are the header stamps (ROS time at processing), in us.
Frame numbers come from ROS 1 ``header.seq`` when it counts up, otherwise from the stamps and
the frame rate (gaps of more than half a period are dropped frames).
"""

from __future__ import annotations

import heapq
import struct
from collections.abc import Iterator, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from kinegait.stages.common.recording import (
    RawFrame,
    RecordingError,
    RecordingMeta,
    RecordingReader,
    check_frame_array,
    reader_counts,
    unmirror_intrinsics,
    write_recording,
)
from pydantic import Field

from kinegait.stage import SourceStage, StageConfig, StageContext
from kinegait.store import TrialStore
from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, Intrinsics

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
#: compressed_depth_image_transport ConfigHeader: int32 format, float32 depthParam[2].
CDEPTH_HEADER = struct.Struct("<iff")


def _typestore(ros: int) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)


def bag_paths(path: Path) -> Path | None:
    """The path ``rosbags`` should open for ``path`` (a .bag file or a ROS 2 bag folder), or None."""
    if path.is_file() and path.suffix == ".bag":
        return path
    if path.is_dir() and (path / "metadata.yaml").is_file():
        return path
    if path.is_file() and path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return None


def stamp_ns(header: Any) -> int:
    s = header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def decode_image(msg: Any, where: str) -> np.ndarray:
    """A raw ``sensor_msgs/Image`` as uint16 (mm or counts); 32FC1 metres become mm."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    enc = str(msg.encoding).strip().lower()
    dt: np.dtype
    if enc in ("16uc1", "mono16"):
        bpp, dt = 2, np.dtype(">u2" if msg.is_bigendian else "<u2")
    elif enc == "32fc1":
        bpp, dt = 4, np.dtype(">f4" if msg.is_bigendian else "<f4")
    else:
        raise RecordingError(f"{where}: image encoding {msg.encoding!r}, expected 16UC1, mono16 or 32FC1")
    if step < w * bpp or data.size < step * h:
        raise RecordingError(f"{where}: image data of {data.size} bytes is too short for {w}x{h} {msg.encoding} "
                             f"(step {step})")
    rows = data[: step * h].reshape(h, step)[:, : w * bpp]
    arr = np.ascontiguousarray(rows).view(dt).reshape(h, w)
    if enc == "32fc1":
        return metres_to_mm(arr)
    return arr.astype(np.uint16, copy=False)


def metres_to_mm(z_m: np.ndarray) -> np.ndarray:
    """Float depth in metres to uint16 mm (NaN, inf, <= 0 and > 65.535 m become 0 = invalid)."""
    mm = np.asarray(z_m, dtype=np.float64) * 1000.0
    bad = ~np.isfinite(mm) | (mm <= 0) | (mm > 65535)
    out = np.rint(np.where(bad, 0, mm)).astype(np.uint16)
    return out


def rvl_decode(data: bytes | np.ndarray, n_pixels: int, where: str = "RVL") -> np.ndarray:
    """Decode RVL (Wilson 2017, "Fast lossless depth image compression"; ROS rvl_codec.cpp) to uint16.

    RVL stores alternating runs ``zeros, nonzeros, zigzag(delta_1) .. zigzag(delta_n)`` as
    variable-length integers of 4-bit nibbles (3 data bits, low bits first, high bit = more
    follows), packed most-significant nibble first into little-endian 32-bit words; deltas are
    to the previous non-zero pixel. Vectorised except for one Python step per run.
    """
    raw = np.frombuffer(bytes(data), dtype=np.uint8)
    if n_pixels == 0:
        return np.zeros(0, np.uint16)
    raw = np.concatenate([raw, np.zeros((-raw.size) % 4, np.uint8)])
    words = raw.view("<u4").astype(np.int64)
    nib = ((words[:, None] >> np.arange(28, -4, -4)) & 0xF).reshape(-1)
    last = (nib & 8) == 0  # a value ends at a nibble without the continuation bit
    ends = np.nonzero(last)[0]
    nib, last = nib[: ends[-1] + 1 if ends.size else 0], last[: ends[-1] + 1 if ends.size else 0]  # cut value
    starts = np.concatenate([[0], np.nonzero(last)[0][:-1] + 1])
    vid = np.concatenate([[0], np.cumsum(last)[:-1]])
    shift = 3 * (np.arange(nib.size) - starts[vid])
    if shift.size and shift.max() > 45:
        raise RecordingError(f"{where}: RVL data is damaged (a value longer than 16 nibbles)")
    values = np.add.reduceat((nib & 7) << shift, starts) if nib.size else np.zeros(0, np.int64)
    runs_pix, runs_val, runs_len = [], [], []
    i = pix = 0
    nv = values.size
    while pix < n_pixels:
        if i + 1 >= nv:
            raise RecordingError(f"{where}: RVL data ends after {pix} of {n_pixels} pixels (truncated)")
        pix += int(values[i])
        k = int(values[i + 1])
        i += 2
        if i + k > nv:
            raise RecordingError(f"{where}: RVL data ends after {pix} of {n_pixels} pixels (truncated)")
        if pix + k > n_pixels:
            raise RecordingError(f"{where}: RVL run of {k} pixels at pixel {pix} exceeds the {n_pixels}-pixel image")
        if k:
            runs_pix.append(pix)
            runs_val.append(i)
            runs_len.append(k)
        i += k
        pix += k
    out = np.zeros(n_pixels, np.uint16)
    if runs_len:
        lens = np.asarray(runs_len)
        total = int(lens.sum())
        step = np.arange(total) - np.repeat(np.cumsum(lens) - lens, lens)
        vidx = np.repeat(np.asarray(runs_val), lens) + step
        pidx = np.repeat(np.asarray(runs_pix), lens) + step
        zz = values[vidx]
        deltas = (zz >> 1) ^ -(zz & 1)
        current = np.cumsum(deltas)
        if current.min() < 1 or current.max() > 65535:
            raise RecordingError(f"{where}: RVL data is damaged (decoded depth outside 1..65535)")
        out[pidx] = current.astype(np.uint16)
    return out


def rvl_encode(image: np.ndarray) -> bytes:
    """RVL-encode a uint16 image (row-major); pure Python, for tests and small fixtures."""
    flat = [int(v) for v in np.asarray(image, dtype=np.uint16).reshape(-1)]
    words: list[int] = []
    state = {"word": 0, "n": 0}

    def put(value: int) -> None:
        while True:
            nibble = value & 7
            value >>= 3
            if value:
                nibble |= 8
            state["word"] = ((state["word"] << 4) | nibble) & 0xFFFFFFFF
            state["n"] += 1
            if state["n"] == 8:
                words.append(state["word"])
                state["word"], state["n"] = 0, 0
            if not value:
                return

    i, n, previous = 0, len(flat), 0
    while i < n:
        j = i
        while j < n and flat[j] == 0:
            j += 1
        put(j - i)
        k = j
        while k < n and flat[k] != 0:
            k += 1
        put(k - j)
        for v in flat[j:k]:
            d = v - previous
            put((d << 1) ^ (d >> 31))
            previous = v
        i = k
    if state["n"]:
        words.append((state["word"] << (4 * (8 - state["n"]))) & 0xFFFFFFFF)
    return np.asarray(words, dtype="<u4").tobytes()


def _imdecode16(payload: bytes | np.ndarray, where: str) -> np.ndarray:
    buf = np.frombuffer(payload, dtype=np.uint8) if isinstance(payload, bytes | bytearray | memoryview) else payload
    img = cv2.imdecode(np.asarray(buf, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if len(buf) else None
    if img is None:
        raise RecordingError(f"{where}: compressed payload is not a readable PNG/TIFF image")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise RecordingError(f"{where}: compressed image is {img.dtype} with shape {img.shape}, "
                             "expected 16-bit single channel")
    return img


def decode_compressed(msg: Any, where: str) -> np.ndarray:
    """A ``sensor_msgs/CompressedImage`` (bridge PNG/TIFF or ROS compressedDepth) as uint16."""
    fmt = str(msg.format)
    data = np.asarray(msg.data, dtype=np.uint8)
    low = fmt.lower()
    if "compresseddepth" in low:
        if data.size < CDEPTH_HEADER.size:
            raise RecordingError(f"{where}: compressedDepth payload shorter than its 12-byte header")
        _fmt, quant_a, quant_b = CDEPTH_HEADER.unpack(data[: CDEPTH_HEADER.size].tobytes())
        enc = low.split(";")[0].strip()
        if "rvl" in low:
            # After the ConfigHeader: uint32 width, uint32 height, then the RVL stream.
            body = data[CDEPTH_HEADER.size:]
            if body.size < 8:
                raise RecordingError(f"{where}: compressedDepth RVL payload has no width/height")
            w, h = struct.unpack("<II", body[:8].tobytes())
            img = rvl_decode(body[8:], w * h, where).reshape(h, w)
        else:
            img = _imdecode16(data[CDEPTH_HEADER.size:], where)
        if enc == "32fc1":
            q = img.astype(np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                z = np.where(img > 0, quant_a / (q - quant_b), np.nan)
            return metres_to_mm(z)
        return img
    head = data[:4].tobytes()
    if not (head.startswith(b"\x89PNG") or head in (b"II*\x00", b"MM\x00*")):
        raise RecordingError(f"{where}: compressed format {fmt!r} is not PNG or TIFF (16-bit frames cannot be JPEG)")
    return _imdecode16(data, where)


def intrinsics_from_camera_info(msg: Any, where: str) -> Intrinsics:
    """K and D ([k1, k2, p1, p2, k3], plumb_bob) of a ``sensor_msgs/CameraInfo`` (ROS 1 or 2 names)."""
    k = np.asarray(getattr(msg, "k", getattr(msg, "K", [])), dtype=float).reshape(-1)
    d = np.asarray(getattr(msg, "d", getattr(msg, "D", [])), dtype=float).reshape(-1)
    if k.size != 9 or k[0] <= 0 or k[4] <= 0:
        raise RecordingError(f"{where}: camera_info K is {k.tolist()}, expected a 3x3 camera matrix")
    model = str(msg.distortion_model or "plumb_bob")
    if d.size and model not in ("plumb_bob", "rational_polynomial"):
        raise RecordingError(f"{where}: distortion model {model!r}, expected plumb_bob")
    d = np.concatenate([d, np.zeros(max(0, 5 - d.size))])
    return Intrinsics(fx=float(k[0]), fy=float(k[4]), cx=float(k[2]), cy=float(k[5]),
                      k1=float(d[0]), k2=float(d[1]), p1=float(d[2]), p2=float(d[3]), k3=float(d[4]))


def _select(topics: dict[str, str], base: str, name: str) -> tuple[str, str] | None:
    """(topic, msgtype) of image ``name`` under ``base``: raw first, then the compressed transports."""
    for suffix, want in (("", IMAGE), ("/compressed", COMPRESSED), ("/compressedDepth", COMPRESSED)):
        t = f"{base}/{name}{suffix}"
        if topics.get(t) == want:
            return t, want
    return None


class RosbagReader(RecordingReader):
    """kinect2_bridge IR + depth from a ROS 1 ``.bag`` or a ROS 2 bag folder."""

    format = "rosbag"

    def __init__(self, path: str | Path, *, base_topic: str = "/kinect2/sd",
                 depth_topic: Literal["auto", "image_depth", "image_depth_rect"] = "auto",
                 frame_rate_hz: float = 0.0, pair_tolerance_s: float = 0.0, mirrored: bool = False,
                 camera_info_cx: Literal["as-published", "flip"] = "as-published") -> None:
        super().__init__(path)
        bag = bag_paths(self.path)
        if bag is None:
            raise RecordingError(f"{self.path}: not a ROS bag (a .bag file or a folder with metadata.yaml)")
        self.bag = bag
        self.base = base_topic.rstrip("/")
        self.depth_choice = depth_topic
        self.rate_override = float(frame_rate_hz)
        self.tol_ns = round(pair_tolerance_s * 1e9)
        self.mirrored = bool(mirrored)
        self.cx_mode = camera_info_cx
        self.unpaired = 0
        self._reader: Any = None

    @classmethod
    def accepts(cls, path: str | Path) -> bool:
        return bag_paths(Path(path)) is not None

    def _open(self) -> Any:
        from rosbags.highlevel import AnyReader

        if self._reader is None:
            try:
                r = AnyReader([self.bag], default_typestore=_typestore(2))
                r.open()
            except Exception as exc:  # rosbags raises its own error types for damaged bags
                # a damaged index record trips a bare `assert` in rosbags: say what that means
                detail = str(exc) or "a record or the chunk index is damaged (truncated or overwritten bag?)"
                raise RecordingError(f"{self.bag}: cannot open ROS bag: {type(exc).__name__}: {detail}") from exc
            self._reader = r
        return self._reader

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    @cached_property
    def topics(self) -> dict[str, tuple[str, str]]:
        r = self._open()
        avail = {c.topic: c.msgtype for c in r.connections}
        ir = _select(avail, self.base, "image_ir")
        if self.depth_choice == "auto":
            depth = _select(avail, self.base, "image_depth") or _select(avail, self.base, "image_depth_rect")
        else:
            depth = _select(avail, self.base, self.depth_choice)
        if ir is None or depth is None:
            which = "image_ir" if ir is None else ("image_depth or image_depth_rect" if self.depth_choice == "auto"
                                                   else self.depth_choice)
            raise RecordingError(f"{self.bag}: no {self.base}/{which} topic (raw, /compressed or /compressedDepth); "
                                 f"the bag has {sorted(avail)}")
        info = f"{self.base}/camera_info"
        if avail.get(info) != CAMERA_INFO:
            raise RecordingError(f"{self.bag}: no {info} topic (sensor_msgs/CameraInfo) for the intrinsics; "
                                 f"the bag has {sorted(avail)}")
        return {"ir": ir, "depth": depth, "info": (info, CAMERA_INFO)}

    def _connections(self, *topics: str) -> list[Any]:
        return [c for c in self._open().connections if c.topic in topics]

    def _messages(self, *topics: str) -> Iterator[tuple[Any, int, bytes]]:
        """(connection, bag time, raw bytes) of ``topics``; damaged bag data becomes a RecordingError."""
        it = self._open().messages(connections=self._connections(*topics))
        n = 0
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except Exception as exc:  # rosbags' reader errors for damaged chunks / databases
                raise RecordingError(f"{self.bag}: damaged bag data after {n} messages of {', '.join(topics)}: "
                                     f"{type(exc).__name__}: {exc}") from exc
            n += 1
            yield item

    def _deserialize(self, raw: bytes, conn: Any, where: str) -> Any:
        try:
            return self._open().deserialize(raw, conn.msgtype)
        except Exception as exc:  # truncated or foreign message bytes
            raise RecordingError(f"{where}: cannot deserialize {conn.msgtype}: {type(exc).__name__}: {exc}") from exc

    @cached_property
    def meta(self) -> RecordingMeta:
        topics = self.topics
        info_topic = topics["info"][0]
        k: Intrinsics | None = None
        width = height = 0
        for conn, _t, raw in self._messages(info_topic):
            msg = self._deserialize(raw, conn, f"{self.bag}: {info_topic}")
            k = intrinsics_from_camera_info(msg, f"{self.bag}: {info_topic}")
            width, height = int(msg.width), int(msg.height)
            break
        if k is None:
            raise RecordingError(f"{self.bag}: {info_topic} has no messages (intrinsics unknown)")
        if self.cx_mode == "flip":
            k = unmirror_intrinsics(k, width)
        rate = self.rate_override
        # Bag receive times need no deserialisation: a cheap rate estimate.
        times = [t for _c, t, _r in self._messages(topics["ir"][0])]
        measured = float(1e9 / np.median(np.diff(times))) if len(times) > 1 and np.median(np.diff(times)) > 0 else 0.0
        if rate <= 0:
            rate = round(measured, 3) if measured > 0 else 30.0
        details = {"ir_topic": topics["ir"][0], "depth_topic": topics["depth"][0], "camera_info_topic": info_topic,
                   "camera_info_cx": self.cx_mode, "measured_rate_hz": measured, "n_ir_messages": len(times),
                   "timestamps": "header stamps (ROS time), us"}
        return RecordingMeta(format=self.format, path=str(self.path), width=width or 512, height=height or 424,
                             frame_rate_hz=rate, mirrored=self.mirrored, intrinsics=k or KINECT_V2_DEFAULT_INTRINSICS,
                             details=details, sources={"intrinsics": f"{self.bag}: {info_topic}"})

    def _images(self) -> Iterator[tuple[str, int, int | None, np.ndarray, str]]:
        """(kind, stamp_ns, seq, image, where) in bag order."""
        topics = self.topics
        kinds = {topics["ir"][0]: "ir", topics["depth"][0]: "depth"}
        counts = {"ir": 0, "depth": 0}
        last: dict[str, int] = {}
        for conn, _t, raw in self._messages(*kinds):
            kind = kinds[conn.topic]
            where = f"{self.bag}: {conn.topic} message {counts[kind]}"
            counts[kind] += 1
            msg = self._deserialize(raw, conn, where)
            ns = stamp_ns(msg.header)
            sec, nanosec = int(msg.header.stamp.sec), int(msg.header.stamp.nanosec)
            if sec < 0 or not 0 <= nanosec < 1_000_000_000:
                # ROS time is never negative (ROS 1's is unsigned, rclcpp refuses it) and nanosec < 1 s:
                # such a stamp was stored as a time before 1970 (a corrupt message, or an int32 overflow)
                raise RecordingError(f"{where}: header stamp {sec} s {nanosec} ns is not a ROS time (expected sec >= 0 "
                                     "and nanosec 0-999999999): a corrupt message?")
            if kind in last and ns <= last[kind]:
                # one publisher's stamps only increase; a repeated or earlier stamp paired with another
                # frame's image, and the frames after it were dropped as "two pairs in one frame slot"
                raise RecordingError(f"{where}: header stamp {ns} ns is {'the same as' if ns == last[kind] else 'before'}"
                                     f" the previous message's {last[kind]} ns (expected increasing stamps on "
                                     f"{conn.topic})")
            last[kind] = ns
            img = decode_image(msg, where) if conn.msgtype == IMAGE else decode_compressed(msg, where)
            seq = getattr(msg.header, "seq", None)
            yield kind, ns, (int(seq) if seq is not None else None), img, where

    def frames(self) -> Iterator[RawFrame]:
        meta = self.meta
        pending: dict[str, dict[int, tuple[np.ndarray, int | None, str]]] = {"ir": {}, "depth": {}}
        ready: list[tuple[int, int, int | None, np.ndarray, np.ndarray]] = []
        n_pairs = 0
        self.unpaired = 0
        self.same_slot = 0  # pairs skipped: their stamps fell in an earlier pair's frame slot
        first_ns: int | None = None
        use_seq: bool | None = None
        last_seq: int | None = None
        period_ns = 1e9 / meta.frame_rate_hz

        def emit(item: tuple[int, int, int | None, np.ndarray, np.ndarray]) -> RawFrame:
            nonlocal first_ns, use_seq, last_seq
            ns, _order, seq, ir, depth = item
            if first_ns is None:
                first_ns = ns
                use_seq = seq is not None and seq > 0
            if use_seq and seq is not None and (last_seq is None or seq > last_seq):
                number = int(seq)
                last_seq = seq
            else:
                use_seq = False
                number = round((ns - first_ns) / period_ns)
            return RawFrame(number=number, ir=ir, depth=depth, timestamp_us=ns // 1000)

        last_number: int | None = None
        for kind, ns, seq, img, where in self._images():
            check_frame_array(img, f"{kind} image", where, meta.height, meta.width)
            other = "depth" if kind == "ir" else "ir"
            match = ns if ns in pending[other] else None
            if match is None and self.tol_ns:
                near = [s for s in pending[other] if abs(s - ns) <= self.tol_ns]
                match = min(near, key=lambda s: abs(s - ns)) if near else None
            if match is None:
                pending[kind][ns] = (img, seq, where)
                # Messages of one frame arrive close together: anything 30 frames old is unpaired.
                for k in ("ir", "depth"):
                    while len(pending[k]) > 30:
                        pending[k].pop(min(pending[k]))
                        self.unpaired += 1
                continue
            oimg, oseq, _ = pending[other].pop(match)
            ir, depth = (img, oimg) if kind == "ir" else (oimg, img)
            iseq = seq if kind == "ir" else oseq
            heapq.heappush(ready, (min(ns, match), n_pairs, iseq, ir, depth))
            n_pairs += 1
            if len(ready) > 8:
                f = emit(heapq.heappop(ready))
                if last_number is not None and f.number <= last_number:
                    self.same_slot += 1  # two pairs mapped to one frame slot (jittery stamps): keep the first
                    continue
                last_number = f.number
                yield f
        while ready:
            f = emit(heapq.heappop(ready))
            if last_number is not None and f.number <= last_number:
                self.same_slot += 1
                continue
            last_number = f.number
            yield f
        self.unpaired += len(pending["ir"]) + len(pending["depth"])


def write_kinect2_bag(path: str | Path, ir: np.ndarray, depth: np.ndarray, timestamp_us: Sequence[int] | np.ndarray,
                      *, intrinsics: Intrinsics = KINECT_V2_DEFAULT_INTRINSICS, ros: Literal[1, 2] = 1,
                      transport: Literal["raw", "png", "tiff", "compressedDepth", "compressedDepthRvl"] = "raw",
                      depth_topic: str = "image_depth", base_topic: str = "/kinect2/sd",
                      seq: Sequence[int] | None = None, skip_depth: Sequence[int] = ()) -> Path:
    """Write a kinect2_bridge-like bag (tests, benchmarks): IR, depth and camera_info per frame.

    ``transport`` picks raw 16UC1 images, the bridge's PNG or TIFF ``/compressed`` topics, or
    ROS ``/compressedDepth`` (PNG, or RVL with ``compressedDepthRvl``; for depth, IR then uses the
    bridge's PNG). ``skip_depth``
    lists frame indices whose depth message is left out (unpaired IR).
    """
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2

    path = Path(path)
    ts = _typestore(ros)
    T = ts.types
    n = ir.shape[0]
    seqs = list(seq) if seq is not None else list(range(1, n + 1))
    frame_id = "kinect2_ir_optical_frame"

    def header(i: int) -> Any:
        us = int(timestamp_us[i])
        stamp = T["builtin_interfaces/msg/Time"](sec=us // 1_000_000, nanosec=(us % 1_000_000) * 1000)
        if ros == 1:
            return T["std_msgs/msg/Header"](seq=int(seqs[i]), stamp=stamp, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def image(i: int, arr: np.ndarray) -> Any:
        a = np.ascontiguousarray(arr, dtype="<u2")
        return T[IMAGE](header=header(i), height=a.shape[0], width=a.shape[1], encoding="16UC1", is_bigendian=0,
                        step=a.shape[1] * 2, data=a.view(np.uint8).reshape(-1))

    def compressed(i: int, arr: np.ndarray, kind: str) -> Any:
        if kind == "compressedDepthRvl":
            ok = True
            data = CDEPTH_HEADER.pack(0, 0.0, 0.0) + struct.pack("<II", arr.shape[1], arr.shape[0]) + rvl_encode(arr)
            fmt = "16UC1; compressedDepth rvl"
        elif kind == "compressedDepth":
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
            data = CDEPTH_HEADER.pack(0, 0.0, 0.0) + buf.tobytes()
            fmt = "16UC1; compressedDepth png"
        else:
            ok, buf = cv2.imencode(f".{kind}", np.ascontiguousarray(arr))
            data = buf.tobytes()
            fmt = f"16UC1; {kind} compressed"
        assert ok
        return T[COMPRESSED](header=header(i), format=fmt, data=np.frombuffer(data, dtype=np.uint8))

    k = intrinsics
    kmat = np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1], dtype=np.float64)
    dvec = np.array([k.k1, k.k2, k.p1, k.p2, k.k3], dtype=np.float64)
    pmat = np.array([k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1, 0], dtype=np.float64)

    def info(i: int) -> Any:
        names = ("D", "K", "R", "P") if ros == 1 else ("d", "k", "r", "p")
        kw = dict(zip(names, (dvec, kmat, np.eye(3).reshape(-1), pmat), strict=True))
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return T[CAMERA_INFO](header=header(i), height=ir.shape[1], width=ir.shape[2], distortion_model="plumb_bob",
                              binning_x=0, binning_y=0, roi=roi, **kw)

    ir_kind: str | None  # the compression of each stream (None: raw images)
    depth_kind: str | None
    if transport == "raw":
        ir_t, depth_t, ir_kind, depth_kind = "image_ir", depth_topic, None, None
    elif transport in ("compressedDepth", "compressedDepthRvl"):
        ir_t, depth_t, ir_kind, depth_kind = "image_ir/compressed", f"{depth_topic}/compressedDepth", "png", transport
    else:
        ir_t, depth_t, ir_kind, depth_kind = "image_ir/compressed", f"{depth_topic}/compressed", transport, transport
    serialize = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr
    writer = Writer1(path) if ros == 1 else Writer2(path, version=9)
    with writer as w:
        c_ir = w.add_connection(f"{base_topic}/{ir_t}", COMPRESSED if ir_kind else IMAGE, typestore=ts)
        c_depth = w.add_connection(f"{base_topic}/{depth_t}", COMPRESSED if depth_kind else IMAGE, typestore=ts)
        c_info = w.add_connection(f"{base_topic}/camera_info", CAMERA_INFO, typestore=ts)
        for i in range(n):
            t_ns = int(timestamp_us[i]) * 1000 + 2_000_000  # received a little after the stamp
            w.write(c_info, t_ns, serialize(info(i), CAMERA_INFO))
            m_ir = compressed(i, ir[i], ir_kind) if ir_kind else image(i, ir[i])
            w.write(c_ir, t_ns + 1000, serialize(m_ir, m_ir.__msgtype__))
            if i not in skip_depth:
                m_d = compressed(i, depth[i], depth_kind) if depth_kind else image(i, depth[i])
                w.write(c_depth, t_ns + 2000, serialize(m_d, m_d.__msgtype__))
    return path


class RosbagSource(SourceStage):
    """Read kinect2_bridge IR + depth (raw, PNG/TIFF compressed or compressedDepth) from ROS 1/2 bags."""

    name = "rosbag"
    version = "1.1"  # 1.1: the recording attributes count the pairs skipped in an earlier pair's frame slot

    class Config(StageConfig):
        base_topic: str = Field("/kinect2/sd", description="kinect2_bridge topic prefix (512x424 'sd' images)")
        depth_topic: Literal["auto", "image_depth", "image_depth_rect"] = Field(
            "auto", description="depth image topic; auto = image_depth, else image_depth_rect")
        frame_rate_hz: float = Field(0.0, ge=0, description="nominal frame rate, Hz; 0 = measured from the bag")
        pair_tolerance_s: float = Field(0.0, ge=0, description="max IR/depth stamp difference when pairing, s; "
                                                               "0 = exact (kinect2_bridge)")
        mirrored: bool = Field(False, description="images are libfreenect2-mirrored (kinect2_bridge flips them: "
                                                  "False)")
        camera_info_cx: Literal["as-published", "flip"] = Field(
            "as-published", description="'flip' maps cx -> W-1-cx when camera_info holds the device (unflipped) "
                                        "factory cx while images are flipped (kinect_v2.md 1.1)")
        unmirror: bool = Field(False, description="flip mirrored recordings back (cx -> W-1-cx); bool")

    config: Config  # what Stage.__init__ stores (typed StageConfig there)

    @classmethod
    def accepts(cls, src: str) -> bool:
        return RosbagReader.accepts(src)

    def reader(self, src: str) -> RosbagReader:
        c = self.config
        return RosbagReader(src, base_topic=c.base_topic, depth_topic=c.depth_topic, frame_rate_hz=c.frame_rate_hz,
                            pair_tolerance_s=c.pair_tolerance_s, mirrored=c.mirrored, camera_info_cx=c.camera_info_cx)

    def materialize(self, ctx: StageContext, src: str, store: TrialStore) -> None:
        with self.reader(src) as r:
            attrs = write_recording(r, store, unmirror=self.config.unmirror)
            store.group("recording").attrs.update({**reader_counts(r), **attrs})


__all__ = ["RosbagReader", "RosbagSource", "decode_compressed", "decode_image", "intrinsics_from_camera_info",
           "rvl_decode", "rvl_encode", "write_kinect2_bag"]
