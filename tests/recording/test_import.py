"""`recording` source auto-detection and `kinegait import` (every format, corrupt inputs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import typer
from kinegait.stages.commands.recording import import_recording, register, register_record
from kinegait.stages.common.recording import RecordingError
from kinegait.stages.source.azure_mkv import write_azure_mkv
from kinegait.stages.source.frame_dir import write_frame_dir
from kinegait.stages.source.recording import RecordingSource, detect_format, open_recording
from kinegait.stages.source.rosbag import write_kinect2_bag
from typer.testing import CliRunner

from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.testing import StageContractTests
from kinegait.trial import Intrinsics, TrialInfo

K = Intrinsics(fx=365.0, fy=365.5, cx=256.0, cy=208.0, k1=0.09, k2=-0.27, k3=0.095)
CALIB = {"CalibrationInformation": {"Cameras": [{"Purpose": "CALIBRATION_CameraPurposeDepth", "Intrinsics": {
    "ModelParameters": [0.5, 0.5, 0.7, 0.7, 0.1, 0, 0, 0, 0, 0, 0, 0, 0, 0]}}]}}


class TestRecordingContract(StageContractTests):
    stage_class = RecordingSource


@pytest.fixture
def cli() -> typer.Typer:
    app = typer.Typer()
    register(app)
    register_record(app)
    return app


@pytest.fixture
def recordings(tmp_path: Path, frames6) -> dict[str, tuple[Path, np.ndarray, np.ndarray, np.ndarray]]:
    ir, depth, ts = frames6
    out = {
        "frame-dir": (write_frame_dir(tmp_path / "fd", ir, depth, ts, intrinsics=K), ir, depth, ts),
        "rosbag": (write_kinect2_bag(tmp_path / "b.bag", ir, depth, ts, intrinsics=K, transport="png"), ir, depth, ts),
        "rosbag2": (write_kinect2_bag(tmp_path / "b2", ir, depth, ts, intrinsics=K, ros=2), ir, depth, ts),
    }
    mts = np.arange(6, dtype=np.int64) * 33_000
    mirr = np.zeros((6, 512, 512), np.uint16)  # WFOV 2x2 binned frames are 512 x 512
    mird = np.zeros((6, 512, 512), np.uint16)
    mirr[:, :424], mird[:, :424] = ir, depth
    out["azure-mkv"] = (write_azure_mkv(tmp_path / "a.mkv", mirr, mird, mts, calibration=CALIB), mirr, mird, mts)
    return out


def test_detect_every_format(recordings, tmp_path: Path) -> None:
    for name, (path, *_rest) in recordings.items():
        assert detect_format(path) == name.rstrip("2"), name
        assert RecordingSource.accepts(str(path))
    assert detect_format(tmp_path / "nothing") is None
    (tmp_path / "x.txt").write_text("x")
    assert not RecordingSource.accepts(str(tmp_path / "x.txt"))
    with pytest.raises(RecordingError, match=r"x\.txt: not a recognised recording"):
        open_recording(tmp_path / "x.txt")


def test_recording_source_reads_any_format(recordings, tmp_path: Path) -> None:
    for name, (path, ir, depth, ts) in recordings.items():
        out = tmp_path / f"{name}.zarr"
        with TrialStore.create(out, TrialInfo(trial_id=name)) as store:
            RecordingSource().materialize(StageContext(trial=store.info), str(path), store)
        f = TrialStore.open(out).read_frames(lazy=False)
        np.testing.assert_array_equal(f.ir, ir, err_msg=name)
        np.testing.assert_array_equal(f.depth, depth, err_msg=name)
        np.testing.assert_array_equal(f.timestamp_us, ts, err_msg=name)


def test_import_command_round_trip(cli: typer.Typer, recordings, tmp_path: Path) -> None:
    path, ir, depth, _ts = recordings["frame-dir"]
    out = tmp_path / "walk.zarr"
    res = CliRunner().invoke(cli, ["import", str(path), str(out), "--subject", "S01"])
    assert res.exit_code == 0, res.output
    assert "6 frames (frame-dir)" in res.output
    store = TrialStore.open(out)
    assert store.info.trial_id == "walk" and store.info.subject_id == "S01"
    assert store.info.intrinsics == K
    np.testing.assert_array_equal(store.read_frames(lazy=False).depth, depth)
    # exists -> exit 2; --overwrite replaces it; a store can be imported (copied) too
    assert CliRunner().invoke(cli, ["import", str(path), str(out)]).exit_code == 2
    assert CliRunner().invoke(cli, ["import", str(path), str(out), "--overwrite"]).exit_code == 0
    copy = tmp_path / "copy.zarr"
    assert CliRunner().invoke(cli, ["import", str(out), str(copy)]).exit_code == 0
    np.testing.assert_array_equal(TrialStore.open(copy).read_frames(lazy=False).ir, ir)


def test_import_bad_arguments_exit_2(cli: typer.Typer, recordings, tmp_path: Path) -> None:
    path = recordings["rosbag"][0]
    r = CliRunner().invoke(cli, ["import", str(path), str(tmp_path / "o.zarr"), "--format", "xef"])
    assert r.exit_code == 2 and "--format 'xef'" in r.output
    assert CliRunner().invoke(cli, ["import", str(tmp_path / "missing"), str(tmp_path / "o.zarr")]).exit_code == 2
    assert CliRunner().invoke(cli, ["import", str(path), str(tmp_path / "o.store")]).exit_code == 2


@pytest.mark.parametrize("fmt", ["frame-dir", "rosbag", "azure-mkv"])
def test_corrupt_input_leaves_no_store(cli: typer.Typer, recordings, tmp_path: Path, fmt: str) -> None:
    path = recordings[fmt][0]
    if fmt == "frame-dir":
        victim = path / "000004_depth.png"
        victim.write_bytes(victim.read_bytes()[:100])
    else:
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * 0.7)])
    out = tmp_path / "bad.zarr"
    r = CliRunner().invoke(cli, ["import", str(path), str(out)])
    assert r.exit_code == 1, r.output
    assert path.name in r.output
    assert not out.exists()
    assert not TrialStore.is_store(out)
    tmp_dir = tmp_path / ".kinegait-tmp"
    assert not tmp_dir.exists() or not any(tmp_dir.iterdir())


def test_failed_reimport_keeps_old_store(recordings, tmp_path: Path) -> None:
    path, ir, *_ = recordings["frame-dir"]
    out = tmp_path / "t.zarr"
    import_recording(path, out)
    (path / "000002_ir.png").write_bytes(b"broken")
    with pytest.raises(RecordingError, match=r"000002_ir\.png"):
        import_recording(path, out, overwrite=True)
    np.testing.assert_array_equal(TrialStore.open(out).read_frames(lazy=False).ir, ir)


def test_commands_mounted_in_main_cli() -> None:
    from kinegait.cli import get_app

    names = {c.name for c in get_app().registered_commands}
    assert {"import", "record"} <= names
