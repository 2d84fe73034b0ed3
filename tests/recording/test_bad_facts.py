"""Recordings whose facts no stage can use (a focal length that is NaN, 0 or negative, an infinite
frame rate, floor corners in millimetres) and damaged timestamps.csv / calib_ir.yaml files are
refused at import with the file and key, and no store is published. They were imported as good
stores, and the run failed stages later without naming a file ("OverflowError: cannot convert float
infinity to integer" in identify, "undistortion did not converge" in clean, an OpenCV assertion in
detect), ran to figures from a mirrored camera, or gave a traceback."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.recording import RecordingError
from kinegait.stages.source.frame_dir import FrameDirReader, write_calib_ir_yaml, write_frame_dir
from kinegait.stages.source.rosbag import write_kinect2_bag

from kinegait.store import StoreError, TrialStore
from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS, TrialInfo

N = 4
CORNERS = [[-1.0, 0.9, 1.75], [1.0, 0.9, 1.75], [1.0, 0.9, 3.75], [-1.0, 0.9, 3.75]]


def _dir(tmp_path: Path, **kw) -> Path:
    ir = np.full((N, 8, 10), 100, np.uint16)
    return write_frame_dir(tmp_path / "rec", ir, ir.copy(), np.arange(N) * 33333, floor_corners_camera_m=CORNERS,
                           **kw)


def _import(src: Path, out: Path) -> None:
    from kinegait.stages.commands.recording import import_recording

    import_recording(src, out)


def _edit_meta_text(d: Path, old: str, new: str) -> None:
    text = (d / "meta.json").read_text()
    assert old in text
    (d / "meta.json").write_text(text.replace(old, new, 1))


@pytest.mark.parametrize(("old", "new", "message"), [
    ('"fx": 365.456', '"fx": NaN', r"meta\.json: intrinsics\.fx: nan, expected a positive focal length in px"),
    ('"fx": 365.456', '"fx": -365.456', r"meta\.json: intrinsics\.fx: -365\.456, expected a positive focal length"),
    ('"fy": 365.456', '"fy": 0', r"meta\.json: intrinsics\.fy: 0\.0, expected a positive focal length"),
    ('"cx": 254.878', '"cx": Infinity', r"meta\.json: intrinsics\.cx: inf, expected a finite number"),
    ('"frame_rate_hz": 30.0', '"frame_rate_hz": Infinity', r"meta\.json: field 'frame_rate_hz': .*finite"),
    ('"depth_unit_mm": 1.0', '"depth_unit_mm": Infinity', r"meta\.json: field 'depth_unit_mm': .*finite"),
    ('"depth_unit_mm": 1.0', '"depth_unit_mm": 0.001', r"meta\.json: depth_unit_mm: 0\.001 mm per count, "
                                                       r"expected 0\.01-100"),  # the review: 16-bit counts end at 65 mm
    ('-1.0,', 'NaN,', r"meta\.json: field 'floor_corners_camera_m\.0\.0': .*finite"),
])
def test_meta_json_value_no_stage_can_use_is_refused_at_import(tmp_path: Path, old: str, new: str,
                                                               message: str) -> None:
    d = _dir(tmp_path)
    _edit_meta_text(d, old, new)
    with pytest.raises(RecordingError, match=message):
        _import(d, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


@pytest.mark.parametrize(("corners", "message"), [
    ([[v * 1000 for v in c] for c in CORNERS], r"a coordinate beyond 20 m \(millimetres given for metres\?\)"),
    ([[0.0, 0.9, 2.0]] * 4, r"the corners lie on one point or line"),
    ([[0.0, 0.9, 2.0], [1.0, 0.9, 2.0], [2.0, 0.9, 2.0], [3.0, 0.9, 2.0]], r"the corners lie on one point or line"),
])
def test_floor_corners_in_mm_or_without_area_are_refused(tmp_path: Path, corners, message: str) -> None:
    d = _dir(tmp_path)
    meta = json.loads((d / "meta.json").read_text())
    meta["floor_corners_camera_m"] = corners
    (d / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match=r"rec/meta\.json: scene\.floor_corners_camera_m: .*" + message):
        _import(d, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()
    # the corners in any order around the square are a floor square
    meta["floor_corners_camera_m"] = [CORNERS[0], CORNERS[2], CORNERS[1], CORNERS[3]]
    (d / "meta.json").write_text(json.dumps(meta))
    _import(d, tmp_path / "u.zarr")
    assert TrialStore.open(tmp_path / "u.zarr").info.scene.floor_corners_camera_m == meta["floor_corners_camera_m"]


def test_calib_ir_yaml_with_a_negative_focal_length_names_the_file(tmp_path: Path) -> None:
    d = _dir(tmp_path, write_meta=False)
    write_calib_ir_yaml(d / "calib_ir.yaml", KINECT_V2_DEFAULT_INTRINSICS.model_copy(update={"fx": -365.0}))
    with pytest.raises(RecordingError, match=r"rec/calib_ir\.yaml: intrinsics\.fx: -365\.0, expected a positive"):
        _import(d, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


@pytest.mark.parametrize(("text", "message"), [
    (b"%YAML:1.0\ncameraMatrix: [1, 2\n", r"not an OpenCV FileStorage YAML file \(line 2: .*\)"),
    (b"", r"the file is empty \(0 bytes"),
    (b"\xff\xfe\x00garbage", r"not an OpenCV FileStorage YAML file"),
])
def test_damaged_calib_ir_yaml_is_an_error_naming_it(tmp_path: Path, text: bytes, message: str) -> None:
    """OpenCV's parser error reached the user as a SystemError traceback."""
    d = _dir(tmp_path, write_meta=False)
    (d / "calib_ir.yaml").write_bytes(text)
    with pytest.raises(RecordingError, match=r"rec/calib_ir\.yaml: " + message):
        _ = FrameDirReader(d).meta


@pytest.mark.parametrize(("row", "message"), [
    ("2,inf", r"line 4: expected 'frame,timestamp_us' integers, got \['2', 'inf'\]"),  # was an OverflowError
    ("2,1e30", r"line 4: timestamp 1e30 us is out of range"),  # was an OverflowError writing the store
    ("2," + "9" * 200_000, r"line 4: not a CSV row: field larger than field limit"),  # was a bare csv.Error
])
def test_timestamp_that_is_no_int64_is_an_error_with_its_line(tmp_path: Path, row: str, message: str) -> None:
    d = _dir(tmp_path)
    rows = (d / "timestamps.csv").read_text().splitlines()
    rows[3] = row
    (d / "timestamps.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(RecordingError, match=r"rec/timestamps\.csv: " + message):
        _import(d, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def test_truncated_or_seconds_timestamps_say_so(tmp_path: Path) -> None:
    d = _dir(tmp_path)
    text = (d / "timestamps.csv").read_text()
    (d / "timestamps.csv").write_text(text.rstrip("\n")[:-3])  # the last row "3,99999" cut to "3,99"
    with pytest.raises(RecordingError, match=r"line 5: frame 3 at 99 us is not after frame 2 .*\(the file ends "
                                             r"inside this line: truncated\?\)"):
        _ = FrameDirReader(d).timestamps_us
    rows = text.splitlines()
    (d / "timestamps.csv").write_text("\n".join([rows[0]] + [f"{i},{i / 30:.6f}" for i in range(N)]) + "\n")
    with pytest.raises(RecordingError, match=r"fractional values such as '0\.033333': expected whole microseconds, "
                                             "not seconds"):
        _ = FrameDirReader(d).timestamps_us


def test_timestamps_csv_that_is_a_folder_is_not_skipped(tmp_path: Path) -> None:
    """It was taken as absent: the timestamps were derived from the frame numbers without a word."""
    d = _dir(tmp_path)
    (d / "timestamps.csv").unlink()
    (d / "timestamps.csv").mkdir()
    with pytest.raises(RecordingError, match=r"rec/timestamps\.csv: is a folder, expected a CSV file"):
        _import(d, tmp_path / "t.zarr")


def test_ros_camera_info_with_nan_focal_length_names_the_topic(tmp_path: Path) -> None:
    ir = np.full((N, 424, 512), 100, np.uint16)
    bag = write_kinect2_bag(tmp_path / "r.bag", ir, ir.copy(), np.arange(N) * 33333 + 10**6,
                            intrinsics=KINECT_V2_DEFAULT_INTRINSICS.model_copy(update={"fx": float("nan")}))
    with pytest.raises(RecordingError, match=r"r\.bag: /kinect2/sd/camera_info: intrinsics\.fx: nan, expected a "
                                             "positive focal length"):
        _import(bag, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


@pytest.mark.parametrize(("key", "value", "message"), [
    (("intrinsics", "fx"), -1.0, r"attribute kinegait\.intrinsics\.fx: -1\.0, expected a positive focal length"),
    (("frame_rate_hz",), float("inf"), r"attribute kinegait\.frame_rate_hz: inf, expected a positive number \(Hz\)"),
    (("scene", "floor_corners_camera_m"), [[float("nan"), 0.0, 0.0]] * 4,
     r"attribute kinegait\.scene\.floor_corners_camera_m: .*expected finite coordinates in m"),
])
def test_store_with_facts_no_stage_can_use_is_refused_when_opened(tmp_path: Path, key, value, message: str) -> None:
    """A store written before these checks (or edited): it failed in identify or clean, naming no file."""
    path = tmp_path / "t.zarr"
    with TrialStore.create(path, TrialInfo(trial_id="t")) as s:
        s.frames_writer(8, 10).append(np.ones((N, 8, 10), np.uint16), np.ones((N, 8, 10), np.uint16),
                                      np.arange(N, dtype=np.int64) * 33333)
    meta = json.loads((path / "zarr.json").read_text())
    target = meta["attributes"]["kinegait"]
    for k in key[:-1]:
        target = target[k]
    target[key[-1]] = value
    (path / "zarr.json").write_text(json.dumps(meta))  # NaN / Infinity, as Python's json writes them
    with pytest.raises(StoreError, match=r"t\.zarr/zarr\.json: " + message):
        TrialStore.open(path)
