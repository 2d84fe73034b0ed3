"""ROS 1 / ROS 2 kinect2_bridge bags: every transport, pairing, drops, errors (bags written with rosbags)."""

from __future__ import annotations

import struct
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from kinegait.stages.common.recording import RecordingError
from kinegait.stages.source.rosbag import (
    RosbagReader,
    RosbagSource,
    decode_compressed,
    decode_image,
    rvl_decode,
    rvl_encode,
    write_kinect2_bag,
)

from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.testing import StageContractTests
from kinegait.trial import Intrinsics, TrialInfo

K = Intrinsics(fx=366.4, fy=367.1, cx=255.6, cy=204.0, k1=0.1095, k2=-0.3146, p1=-0.00126, p2=-0.00072, k3=0.1257)


class TestRosbagContract(StageContractTests):
    stage_class = RosbagSource


def bag_name(tmp_path: Path, ros: int, stem: str = "b") -> Path:
    return tmp_path / (f"{stem}.bag" if ros == 1 else stem)


def materialize(src: Path, out: Path, **config) -> TrialStore:
    stage = RosbagSource(config)
    with TrialStore.create(out, TrialInfo(trial_id="t")) as store:
        stage.materialize(StageContext(trial=store.info), str(src), store)
    return TrialStore.open(out)


@pytest.mark.parametrize("ros", [1, 2])
@pytest.mark.parametrize("transport", ["raw", "png", "tiff", "compressedDepth"])
def test_round_trip(tmp_path: Path, frames6, ros: int, transport: str) -> None:
    ir, depth, ts = frames6
    n = 4
    src = write_kinect2_bag(bag_name(tmp_path, ros), ir[:n], depth[:n], ts[:n], intrinsics=K, ros=ros,
                            transport=transport)
    assert RosbagSource.accepts(str(src))
    store = materialize(src, tmp_path / "t.zarr")
    f = store.read_frames(lazy=False)
    np.testing.assert_array_equal(f.ir, ir[:n])
    np.testing.assert_array_equal(f.depth, depth[:n])
    np.testing.assert_array_equal(f.timestamp_us, ts[:n])
    assert store.info.intrinsics == K
    assert store.info.mirrored is False
    assert store.info.frame_rate_hz == pytest.approx(30.0, abs=0.01)
    rec = store.root["recording"]
    assert rec.attrs["n_dropped"] == 0 and rec.attrs["unpaired_messages"] == 0
    assert rec.attrs["details"]["ir_topic"].startswith("/kinect2/sd/image_ir")


def test_ros1_dropped_frames_from_seq(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    seq = [10, 11, 14, 15, 16, 20]
    src = write_kinect2_bag(tmp_path / "b.bag", ir, depth, ts, ros=1, seq=seq)
    store = materialize(src, tmp_path / "t.zarr")
    rec = store.root["recording"]
    np.testing.assert_array_equal(rec["frame_number"][...], seq)
    assert rec.attrs["dropped_ranges"] == [[12, 13], [17, 19]]
    assert rec.attrs["n_dropped"] == 5


def test_ros2_dropped_frames_from_stamps_and_unpaired(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    stamps = ts.copy()
    stamps[3:] += 2 * 33_333  # two frames missing before the 4th
    src = write_kinect2_bag(tmp_path / "b2", ir, depth, stamps, ros=2, skip_depth=[1])
    store = materialize(src, tmp_path / "t.zarr", frame_rate_hz=30.0)
    rec = store.root["recording"]
    # frame 1 has no depth: unpaired, and counted as a dropped frame
    np.testing.assert_array_equal(rec["frame_number"][...], [0, 2, 5, 6, 7])
    assert rec.attrs["dropped_ranges"] == [[1, 1], [3, 4]]
    assert rec.attrs["unpaired_messages"] == 1
    np.testing.assert_array_equal(store.read_frames(lazy=False).ir, ir[[0, 2, 3, 4, 5]])


def test_depth_rect_topic_and_choice(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_kinect2_bag(tmp_path / "b.bag", ir[:2], depth[:2], ts[:2], ros=1, depth_topic="image_depth_rect")
    store = materialize(src, tmp_path / "t.zarr")
    assert store.root["recording"].attrs["details"]["depth_topic"] == "/kinect2/sd/image_depth_rect"
    with pytest.raises(RecordingError, match=r"b\.bag: no /kinect2/sd/image_depth topic"):
        materialize(src, tmp_path / "u.zarr", depth_topic="image_depth")
    assert not (tmp_path / "u.zarr").exists()


def test_mirroring_options(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_kinect2_bag(tmp_path / "b.bag", ir[:2], depth[:2], ts[:2], intrinsics=K, ros=1)
    s1 = materialize(src, tmp_path / "a.zarr", camera_info_cx="flip")
    assert s1.info.intrinsics.cx == pytest.approx(511 - K.cx) and s1.info.mirrored is False
    s2 = materialize(src, tmp_path / "b.zarr", mirrored=True)
    assert s2.info.mirrored is True
    np.testing.assert_array_equal(s2.read_frames(lazy=False).ir, ir[:2])
    s3 = materialize(src, tmp_path / "c.zarr", mirrored=True, unmirror=True)
    assert s3.info.mirrored is False and s3.info.intrinsics.cx == pytest.approx(511 - K.cx)
    np.testing.assert_array_equal(s3.read_frames(lazy=False).depth, depth[:2, :, ::-1])


def test_error_missing_topics_name_bag(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_kinect2_bag(tmp_path / "b.bag", ir[:1], depth[:1], ts[:1], ros=1, base_topic="/other")
    with pytest.raises(RecordingError, match=r"b\.bag: no /kinect2/sd/image_ir topic"):
        list(RosbagReader(src).frames())
    assert list(RosbagReader(src, base_topic="/other").frames())


def test_error_wrong_size_names_message(tmp_path: Path) -> None:
    small = np.zeros((2, 240, 320), np.uint16)
    src = write_kinect2_bag(tmp_path / "b.bag", small, small, [0, 33333], ros=1)
    r = RosbagReader(src)
    assert r.meta.width == 320  # camera_info says 320 x 240: consistent
    bad = write_kinect2_bag(tmp_path / "c.bag", small, np.zeros((2, 200, 320), np.uint16), [0, 33333], ros=1)
    with pytest.raises(RecordingError, match=r"c\.bag: /kinect2/sd/image_depth message 0: depth image is 320x200 px"):
        list(RosbagReader(bad).frames())


def test_error_not_a_bag(tmp_path: Path) -> None:
    p = tmp_path / "x.bag"
    p.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 50)
    with pytest.raises(RecordingError, match=r"x\.bag: cannot open ROS bag"):
        list(RosbagReader(p).frames())
    with pytest.raises(RecordingError, match="not a ROS bag"):
        RosbagReader(tmp_path / "nothing.txt")


def test_truncated_bag_never_publishes_store(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_kinect2_bag(tmp_path / "b.bag", ir, depth, ts, ros=1)
    data = src.read_bytes()
    src.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match=r"b\.bag"):
        materialize(src, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def test_damaged_ros2_bag_never_publishes_store(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_kinect2_bag(tmp_path / "b2", ir, depth, ts, ros=2)
    db = next(src.glob("*.db3"))
    data = db.read_bytes()
    db.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match=r"b2"):
        materialize(src, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def _img(data: np.ndarray, enc: str, bigendian: int = 0, h: int = 2, w: int = 3, step: int | None = None):
    return SimpleNamespace(height=h, width=w, encoding=enc, is_bigendian=bigendian, step=step or data.size // h,
                           data=data)


def test_decode_image_encodings() -> None:
    a = np.array([[1, 2, 3], [400, 500, 65535]], np.uint16)
    np.testing.assert_array_equal(decode_image(_img(a.astype("<u2").view(np.uint8).ravel(), "16UC1"), "w"), a)
    np.testing.assert_array_equal(decode_image(_img(a.astype(">u2").view(np.uint8).ravel(), "mono16", 1), "w"), a)
    padded = np.zeros((2, 8), np.uint8)
    padded[:, :6] = a.astype("<u2").view(np.uint8)
    np.testing.assert_array_equal(decode_image(_img(padded.ravel(), "16UC1", step=8), "w"), a)
    z = np.array([[0.5, np.nan, 2.0005], [0.0, -1.0, 4.5]], "<f4")
    np.testing.assert_array_equal(decode_image(_img(z.view(np.uint8).ravel(), "32FC1"), "w"),
                                  [[500, 0, 2000], [0, 0, 4500]])
    with pytest.raises(RecordingError, match=r"where: image encoding 'bgr8'"):
        decode_image(_img(np.zeros(18, np.uint8), "bgr8"), "where")
    with pytest.raises(RecordingError, match="too short"):
        decode_image(_img(np.zeros(4, np.uint8), "16UC1", step=6), "where")


def test_decode_compressed_depth_32f_and_rvl() -> None:
    z = np.array([[0.5, 1.0], [2.5, np.nan]])
    qa, qb = 100.0, 50.0  # compressed_depth_image_transport quantisation: q = qa / z + qb
    q = np.where(np.isfinite(z), qa / np.nan_to_num(z, nan=1) + qb, 0).astype(np.uint16)
    _ok, png = cv2.imencode(".png", q)
    msg = SimpleNamespace(format="32FC1; compressedDepth png",
                          data=np.frombuffer(struct.pack("<iff", 0, qa, qb) + png.tobytes(), np.uint8))
    np.testing.assert_allclose(decode_compressed(msg, "w"), [[500, 1000], [2500, 0]], atol=3)
    msg.format = "16UC1; compressedDepth rvl"
    with pytest.raises(RecordingError, match="where: RVL"):
        decode_compressed(msg, "where")  # a PNG is no RVL stream
    jpg = SimpleNamespace(format="mono8; jpeg compressed", data=np.frombuffer(b"\xff\xd8\xff\xe0junk", np.uint8))
    with pytest.raises(RecordingError, match="where: compressed format 'mono8; jpeg compressed' is not PNG or TIFF"):
        decode_compressed(jpg, "where")
    broken = SimpleNamespace(format="16UC1; png compressed", data=np.frombuffer(b"\x89PNG\r\n\x1a\nxx", np.uint8))
    with pytest.raises(RecordingError, match="where: compressed payload is not a readable"):
        decode_compressed(broken, "where")


def test_rvl_codec_round_trip_and_damage() -> None:
    rng = np.random.default_rng(1)
    img = (rng.integers(0, 2, (30, 41)) * rng.integers(1, 65535, (30, 41))).astype(np.uint16)
    img[:5] = 0  # a long zero run
    img[7, :] = 65535
    data = rvl_encode(img)
    np.testing.assert_array_equal(rvl_decode(data, img.size).reshape(img.shape), img)
    np.testing.assert_array_equal(rvl_decode(rvl_encode(np.zeros(9, np.uint16)), 9), np.zeros(9))
    with pytest.raises(RecordingError, match=r"where: RVL data ends after \d+ of 1230 pixels"):
        rvl_decode(data[: len(data) // 2], img.size, "where")


def test_compressed_depth_rvl_bag(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_kinect2_bag(tmp_path / "rvl.bag", ir[:2], depth[:2], ts[:2], ros=1, transport="compressedDepthRvl")
    store = materialize(src, tmp_path / "t.zarr")
    f = store.read_frames(lazy=False)
    np.testing.assert_array_equal(f.depth, depth[:2])
    np.testing.assert_array_equal(f.ir, ir[:2])
    assert store.root["recording"].attrs["details"]["depth_topic"] == "/kinect2/sd/image_depth/compressedDepth"


def test_bare_assertion_of_rosbags_is_explained(tmp_path: Path, frames6, monkeypatch) -> None:
    """QA: 4 KB of a bag overwritten in the middle gave 'cannot open ROS bag: AssertionError: '
    (rosbags checks its chunk index with a bare assert), which says nothing of what is wrong."""
    from rosbags.highlevel import AnyReader

    ir, depth, ts = frames6
    src = write_kinect2_bag(tmp_path / "b.bag", ir, depth, ts, ros=1)

    def damaged(self) -> None:
        raise AssertionError

    monkeypatch.setattr(AnyReader, "open", damaged)
    with pytest.raises(RecordingError, match=r"b\.bag: cannot open ROS bag: AssertionError: .*index is damaged"):
        materialize(src, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()
