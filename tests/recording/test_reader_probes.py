"""Bad recordings a user makes that were read, or refused without saying why: a frame directory whose
meta.json is a folder (read as absent: 30 Hz, 1 mm, not mirrored, unsaid), a ROS 2 bag folder copied
without its metadata.yaml ('not a recognised recording'), and a recording whose IR and depth images
never pair ('no frames', naming no cause)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.commands.recording import import_recording
from kinegait.stages.common.recording import RecordingError
from kinegait.stages.source.frame_dir import write_calib_ir_yaml, write_frame_dir
from kinegait.stages.source.rosbag import write_kinect2_bag

from kinegait.store import TrialStore
from kinegait.trial import KINECT_V2_DEFAULT_INTRINSICS


def _frames(n: int) -> np.ndarray:
    return np.full((n, 424, 512), 100, np.uint16)


def test_frame_dir_whose_meta_json_is_a_folder_is_refused(tmp_path: Path) -> None:
    d = write_frame_dir(tmp_path / "rec", _frames(3), _frames(3), np.arange(3) * 33_333, write_meta=False)
    write_calib_ir_yaml(d / "calib_ir.yaml", KINECT_V2_DEFAULT_INTRINSICS)
    import_recording(d, tmp_path / "ok.zarr")  # an iai_kinect2 dump without meta.json: the defaults, as documented
    assert TrialStore.open(tmp_path / "ok.zarr").info.frame_rate_hz == 30.0
    (d / "meta.json").mkdir()
    with pytest.raises(RecordingError, match=r"rec/meta\.json: is a folder, expected the frame directory's JSON file"):
        import_recording(d, tmp_path / "t.zarr")
    assert not (tmp_path / "t.zarr").exists()


def test_ros2_bag_folder_without_metadata_yaml_says_so(tmp_path: Path) -> None:
    bag = write_kinect2_bag(tmp_path / "r2", _frames(3), _frames(3), np.arange(3) * 33_333 + 10**6, ros=2)
    copy = tmp_path / "copied"
    copy.mkdir()
    for f in bag.iterdir():
        if f.name != "metadata.yaml":
            shutil.copy(f, copy / f.name)
    with pytest.raises(RecordingError, match=r"copied: a ROS 2 bag folder without metadata\.yaml \(it holds r2\.db3\): "
                                             r"copy the bag's metadata\.yaml too, or recreate it with `ros2 bag "
                                             r"reindex`"):
        import_recording(copy, tmp_path / "t.zarr")


def test_recording_whose_images_never_pair_says_why_it_has_no_frames(tmp_path: Path) -> None:
    bag = write_kinect2_bag(tmp_path / "r.bag", _frames(4), _frames(4), np.arange(4) * 33_333 + 10**6, ros=1,
                            skip_depth=[0, 1, 2, 3])
    with pytest.raises(RecordingError, match=r"r\.bag: no frames \(4 IR or depth image\(s\) without a partner at the "
                                             r"same time: one of the two streams is missing"):
        import_recording(bag, tmp_path / "t.zarr")


def test_calib_ir_yaml_of_another_camera_is_refused(tmp_path: Path) -> None:
    """iai_kinect2 writes calib_color.yaml (1920 x 1080) beside calib_ir.yaml; the colour one copied as the IR
    one was read, every pixel's ray wrong."""
    d = write_frame_dir(tmp_path / "rec", _frames(3), _frames(3), np.arange(3) * 33_333, write_meta=False)
    colour = KINECT_V2_DEFAULT_INTRINSICS.model_copy(update={"fx": 1060.0, "fy": 1060.0, "cx": 959.5, "cy": 539.5})
    write_calib_ir_yaml(d / "calib_ir.yaml", colour)
    with pytest.raises(RecordingError, match=r"rec/calib_ir\.yaml: principal point cx = 959\.5 px lies outside the 512 "
                                             r"px wide IR image.*calib_color\.yaml, copied as calib_ir\.yaml\?"):
        import_recording(d, tmp_path / "t.zarr")
    write_calib_ir_yaml(d / "calib_ir.yaml", KINECT_V2_DEFAULT_INTRINSICS)
    import_recording(d, tmp_path / "ok.zarr")
    assert TrialStore.open(tmp_path / "ok.zarr").info.intrinsics.cx == pytest.approx(KINECT_V2_DEFAULT_INTRINSICS.cx)
