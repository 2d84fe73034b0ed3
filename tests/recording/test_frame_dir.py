"""Frame directory reader / writer and the frame-dir source."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from kinegait.stages.common.recording import RecordingError, write_recording
from kinegait.stages.source.frame_dir import (
    FrameDirReader,
    FrameDirSource,
    read_calib_ir_yaml,
    write_calib_ir_yaml,
    write_frame_dir,
)

from kinegait.store import TrialStore
from kinegait.testing import StageContractTests
from kinegait.trial import Intrinsics, TrialInfo

K = Intrinsics(fx=366.9, fy=364.8, cx=243.0, cy=207.7, k1=0.0966, k2=-0.283, p1=0.00016, p2=-0.00051, k3=0.105)


class TestFrameDirContract(StageContractTests):
    stage_class = FrameDirSource


def import_dir(src: Path, out: Path, unmirror: bool = False) -> TrialStore:
    with TrialStore.create(out, TrialInfo(trial_id="t")) as store:
        write_recording(FrameDirReader(src), store, unmirror=unmirror)
    return TrialStore.open(out)


def test_round_trip_intrinsics_timestamps_dropped(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    numbers = [3, 4, 5, 8, 9, 12]  # 6, 7, 10, 11 dropped
    floor = [[-1, 0.9, 2], [1, 0.9, 2], [1, 0.9, 4], [-1, 0.9, 4]]
    src = write_frame_dir(tmp_path / "rec", ir, depth, ts + 7, intrinsics=K, mirrored=True, frame_numbers=numbers,
                          frame_rate_hz=30.0, depth_unit_mm=1.0, floor_corners_camera_m=floor)
    assert FrameDirReader.accepts(src) and FrameDirSource.accepts(str(src))
    store = import_dir(src, tmp_path / "t.zarr")
    f = store.read_frames(lazy=False)
    np.testing.assert_array_equal(f.ir, ir)
    np.testing.assert_array_equal(f.depth, depth)
    np.testing.assert_array_equal(f.timestamp_us, ts + 7)
    assert store.info.intrinsics == K
    assert store.info.mirrored is True
    assert store.info.scene.floor_corners_camera_m == [[float(v) for v in c] for c in floor]
    rec = store.root["recording"]
    np.testing.assert_array_equal(rec["frame_number"][...], numbers)
    assert rec.attrs["n_dropped"] == 4
    assert rec.attrs["dropped_ranges"] == [[6, 7], [10, 11]]
    assert rec.attrs["format"] == "frame-dir"


def test_unmirror_flips_images_and_cx(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_frame_dir(tmp_path / "rec", ir, depth, ts, intrinsics=K, mirrored=True)
    store = import_dir(src, tmp_path / "t.zarr", unmirror=True)
    f = store.read_frames(lazy=False)
    np.testing.assert_array_equal(f.ir, ir[:, :, ::-1])
    assert f.ir[0, 0, -1] == 12345
    assert store.info.mirrored is False
    assert store.info.intrinsics.cx == pytest.approx(511 - K.cx)
    assert store.info.intrinsics.p2 == pytest.approx(-K.p2)
    # not mirrored: unmirror changes nothing
    src2 = write_frame_dir(tmp_path / "rec2", ir, depth, ts, intrinsics=K, mirrored=False)
    store2 = import_dir(src2, tmp_path / "t2.zarr", unmirror=True)
    np.testing.assert_array_equal(store2.read_frames(lazy=False).ir, ir)
    assert store2.info.intrinsics == K


def test_iai_kinect2_dump_with_calib_yaml(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_frame_dir(tmp_path / "calib", ir[:3], depth[:3], ts[:3], digits=4, write_meta=False,
                          write_timestamps=False)
    assert sorted(p.name for p in src.iterdir())[:2] == ["0000_depth.png", "0000_ir.png"]
    assert not FrameDirReader.accepts(src)  # needs meta.json or calib_ir.yaml
    write_calib_ir_yaml(src / "calib_ir.yaml", K)
    assert read_calib_ir_yaml(src / "calib_ir.yaml") == K
    assert FrameDirReader.accepts(src)
    store = import_dir(src, tmp_path / "t.zarr")
    assert store.info.intrinsics == K
    assert store.info.frame_rate_hz == 30.0
    np.testing.assert_array_equal(store.read_frames(lazy=False).timestamp_us, [0, 33333, 66667])


def test_meta_intrinsics_win_over_calib_yaml(tmp_path: Path, frames6) -> None:
    ir, depth, ts = frames6
    src = write_frame_dir(tmp_path / "rec", ir[:2], depth[:2], ts[:2], intrinsics=K)
    write_calib_ir_yaml(src / "calib_ir.yaml", K.model_copy(update={"fx": 1.0}))
    assert FrameDirReader(src).meta.intrinsics == K
    meta = json.loads((src / "meta.json").read_text())
    del meta["intrinsics"]
    (src / "meta.json").write_text(json.dumps(meta))
    assert FrameDirReader(src).meta.intrinsics.fx == 1.0


def _read_all(src: Path) -> None:
    r = FrameDirReader(src)
    _ = r.meta
    list(r.frames())


@pytest.fixture
def rec(tmp_path: Path, frames6) -> Path:
    ir, depth, ts = frames6
    return write_frame_dir(tmp_path / "rec", ir[:3], depth[:3], ts[:3], intrinsics=K)


def test_error_missing_depth_names_file(rec: Path) -> None:
    (rec / "000001_depth.png").unlink()
    with pytest.raises(RecordingError, match=r"000001_depth\.png"):
        _read_all(rec)


def test_error_missing_ir_names_file(rec: Path) -> None:
    (rec / "000002_ir.png").unlink()
    with pytest.raises(RecordingError, match=r"000002_ir\.png"):
        _read_all(rec)


def test_error_8bit_png_names_file(rec: Path) -> None:
    cv2.imwrite(str(rec / "000001_ir.png"), np.zeros((424, 512), np.uint8))
    with pytest.raises(RecordingError, match=r"000001_ir\.png: 8-bit"):
        _read_all(rec)


def test_error_colour_png_names_file(rec: Path) -> None:
    cv2.imwrite(str(rec / "000001_depth.png"), np.zeros((424, 512, 3), np.uint16))
    with pytest.raises(RecordingError, match=r"000001_depth\.png: 3-channel"):
        _read_all(rec)


def test_error_wrong_size_names_file(rec: Path) -> None:
    cv2.imwrite(str(rec / "000002_depth.png"), np.zeros((240, 320), np.uint16))
    with pytest.raises(RecordingError, match=r"000002_depth\.png: depth image is 320x240 px, expected 512x424"):
        _read_all(rec)


def test_error_truncated_png_names_file(rec: Path) -> None:
    p = rec / "000001_ir.png"
    p.write_bytes(p.read_bytes()[:200])
    with pytest.raises(RecordingError, match=r"000001_ir\.png: unreadable"):
        _read_all(rec)


def test_error_frame_name_taken_by_a_folder(rec: Path) -> None:
    """QA: a folder named like a frame file was reported as 'no such file'."""
    (rec / "000001_ir.png").unlink()
    (rec / "000001_ir.png").mkdir()
    with pytest.raises(RecordingError, match=r"000001_ir\.png: is a folder, expected a 16-bit"):
        _read_all(rec)


def test_error_not_png_names_file(rec: Path) -> None:
    (rec / "000000_ir.png").write_text("hello")
    with pytest.raises(RecordingError, match=r"000000_ir\.png: unreadable"):
        _read_all(rec)


def test_error_bad_meta_names_file_and_field(rec: Path) -> None:
    meta = json.loads((rec / "meta.json").read_text())
    meta["frame_rate_hz"] = "fast"
    (rec / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match=r"meta\.json: field 'frame_rate_hz'"):
        _read_all(rec)
    (rec / "meta.json").write_text("{not json")
    with pytest.raises(RecordingError, match=r"meta\.json: not valid JSON"):
        _read_all(rec)


def test_error_no_intrinsics(rec: Path) -> None:
    meta = json.loads((rec / "meta.json").read_text())
    del meta["intrinsics"]
    (rec / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match=r"meta\.json: no 'intrinsics' and no calib_ir\.yaml"):
        _read_all(rec)


def test_error_bad_floor_corners(rec: Path) -> None:
    meta = json.loads((rec / "meta.json").read_text())
    meta["floor_corners_camera_m"] = [[0, 0, 1]]
    (rec / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match=r"meta\.json: 'floor_corners_camera_m' has shape \(1, 3\)"):
        _read_all(rec)


def test_error_timestamps_csv(rec: Path) -> None:
    ts = rec / "timestamps.csv"
    ts.write_text("frame,timestamp_us\n0,100\n1,abc\n2,300\n")
    with pytest.raises(RecordingError, match=r"timestamps\.csv: line 3"):
        _read_all(rec)
    ts.write_text("frame,time\n0,100\n")
    with pytest.raises(RecordingError, match=r"timestamps\.csv: line 1: expected the header"):
        _read_all(rec)
    ts.write_text("frame,timestamp_us\n0,100\n2,300\n")
    with pytest.raises(RecordingError, match=r"timestamps\.csv: no timestamp for frame 1 \(000001_ir\.png\)"):
        _read_all(rec)


def test_error_decreasing_timestamps(tmp_path: Path, rec: Path) -> None:
    (rec / "timestamps.csv").write_text("frame,timestamp_us\n0,100\n1,300\n2,200\n")
    with pytest.raises(RecordingError, match=r"timestamps\.csv: line 4: frame 2 at 200 us is not after frame 1"):
        import_dir(rec, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def test_source_plugin_materialize(tmp_path: Path, rec: Path) -> None:
    from kinegait.stage import StageContext

    src = FrameDirSource({"unmirror": False})
    with TrialStore.create(tmp_path / "s.zarr", TrialInfo(trial_id="s")) as store:
        src.materialize(StageContext(trial=store.info), str(rec), store)
    store = TrialStore.open(tmp_path / "s.zarr")
    assert store.n_frames == 3
    assert src.load(store)["frames"].ir.shape == (3, 424, 512)
