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


# --------------------------------------------------------------- trial stores without frame numbers
def _sim_like_store(path: Path, frames6, gaps_at: tuple[int, ...] = (2, 4)) -> np.ndarray:
    """A store as the simulator writes it: frames and timestamps, no recording/ group; a frame
    dropped before each index in ``gaps_at`` (a 67 ms step at 30 Hz, with 0.5 ms jitter)."""
    ir, depth, _ = frames6
    steps = np.full(5, 33_333, np.int64) + np.array([400, -300, 250, -450, 100])
    for i in gaps_at:
        steps[i - 1] += 33_333
    ts = np.concatenate([[1_000_000], 1_000_000 + np.cumsum(steps)])
    info = TrialInfo(trial_id="S01_T01", subject_id="S01", frame_rate_hz=30.0)
    with TrialStore.create(path, info) as store:
        w = store.frames_writer(424, 512)
        w.append(ir, depth, ts)
    assert "recording" not in TrialStore.open(path).root
    return ts


def test_frame_numbers_from_timestamps() -> None:
    from kinegait.stages.common.recording import dropped_ranges, frame_numbers_from_timestamps

    ts = np.array([0, 33_600, 66_400, 133_500, 166_000, 266_700])  # 1 then 2 frames missing; jitter
    n = frame_numbers_from_timestamps(ts, 30.0)
    np.testing.assert_array_equal(n, [0, 1, 2, 4, 5, 8])
    assert dropped_ranges(n) == [[3, 3], [6, 7]]
    # a step of 1.4 intervals is jitter, not a dropped frame
    np.testing.assert_array_equal(frame_numbers_from_timestamps(np.array([0, 46_700, 80_000]), 30.0), [0, 1, 2])
    with pytest.raises(RecordingError, match="frame rate"):
        frame_numbers_from_timestamps(ts, 0.0)


def test_import_store_counts_dropped_from_timestamps_and_keeps_ids(tmp_path: Path, frames6, cli) -> None:
    """QA: importing a simulated store with 2 gaps of 67 ms said '0 dropped' and reset the
    subject to 'unknown' and the trial to OUT's name."""
    src = tmp_path / "S01_T01.zarr"
    _sim_like_store(src, frames6)
    r = CliRunner().invoke(cli, ["import", str(src), str(tmp_path / "w8.zarr")])
    assert r.exit_code == 0, r.output
    assert "2 dropped" in r.output
    st = TrialStore.open(tmp_path / "w8.zarr")
    assert st.root["recording"].attrs["n_dropped"] == 2
    assert st.root["recording"].attrs["dropped_ranges"] == [[2, 2], [5, 5]]
    assert (st.info.trial_id, st.info.subject_id) == ("S01_T01", "S01")
    # given ids win
    r = CliRunner().invoke(cli, ["import", str(src), str(tmp_path / "g.zarr"), "--subject", "P7",
                                 "--trial-id", "visit2"])
    assert r.exit_code == 0, r.output
    g = TrialStore.open(tmp_path / "g.zarr").info
    assert (g.trial_id, g.subject_id) == ("visit2", "P7")
    # a recording without ids of its own: OUT's name and 'unknown', as before
    attrs_dir = import_recording(write_frame_dir(tmp_path / "fd", *frames6, intrinsics=K), tmp_path / "fd.zarr")
    assert attrs_dir["n_dropped"] == 0
    fd = TrialStore.open(tmp_path / "fd.zarr").info
    assert (fd.trial_id, fd.subject_id) == ("fd", "unknown")


def test_record_replay_of_store_counts_dropped_and_keeps_ids(tmp_path: Path, frames6, cli) -> None:
    src = tmp_path / "S01_T01.zarr"
    _sim_like_store(src, frames6, gaps_at=(3,))
    out = tmp_path / "r.zarr"
    r = CliRunner().invoke(cli, ["record", str(out), "--replay", str(src), "--speed", "0"])
    assert r.exit_code == 0, r.output
    assert "1 dropped" in r.output
    st = TrialStore.open(out)
    assert st.root["recording"].attrs["n_dropped"] == 1
    assert (st.info.trial_id, st.info.subject_id) == ("S01_T01", "S01")


def test_import_of_store_with_truncated_chunk_names_the_chunk(tmp_path: Path, frames6, cli) -> None:
    """QA: a trial store whose frame chunk file was cut short, given to `kinegait import`, ended in
    a zarr traceback ("error during blosc decompression: -1") naming no file."""
    src = tmp_path / "S01_T01.zarr"
    _sim_like_store(src, frames6)
    chunk = next(p for p in (src / "frames" / "ir").rglob("*") if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    out = tmp_path / "copy.zarr"
    r = CliRunner().invoke(cli, ["import", str(src), str(out)])
    assert r.exit_code == 1, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    assert str(chunk) in r.output and "frames 0-5" in r.output, r.output
    assert not out.exists()


def test_overwrite_replaces_trial_stores_only(recordings, tmp_path: Path, cli) -> None:
    """QA: `import SRC OUT --overwrite` replaced OUT whatever it was: a folder of the user's, or the
    frame directory being imported (`import rec.zarr rec.zarr --overwrite`), was lost."""
    fd = recordings["frame-dir"][0]
    same = tmp_path / "rec.zarr"
    fd.rename(same)
    r = CliRunner().invoke(cli, ["import", str(same), str(same), "--overwrite"])
    assert r.exit_code == 2, r.output
    assert "is the recording being imported" in r.output
    assert (same / "meta.json").is_file() and (same / "000000_ir.png").is_file()
    # a trial store is still replaced
    out = tmp_path / "t.zarr"
    assert CliRunner().invoke(cli, ["import", str(same), str(out)]).exit_code == 0
    r = CliRunner().invoke(cli, ["import", str(same), str(out), "--overwrite"])
    assert r.exit_code == 0, r.output
    # ... but not onto itself: it kept its frames and lost its products and truth/ (the bad-input review)
    TrialStore.open(out, mode="r+").root.create_group("truth").attrs["events"] = []
    for args in (["import", str(out), str(out), "--overwrite"], ["record", str(out), "--replay", str(out),
                                                                  "--overwrite"]):
        r = CliRunner().invoke(cli, args)
        assert r.exit_code == 2 and "is the recording being imported" in r.output, r.output
        assert "truth" in TrialStore.open(out).root  # nothing replaced
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "rec.zarr").mkdir()
    r = CliRunner().invoke(cli, ["import", str(same), str(folder / "rec.zarr"), "--overwrite"])
    assert r.exit_code == 2 and "is not a trial store" in r.output, r.output  # a folder of the user's
    # a store kept inside the folder it was imported from can be imported again (the review)
    inner = same / "again.zarr"
    for args in ([], ["--overwrite"]):
        r = CliRunner().invoke(cli, ["import", str(same), str(inner), *args])
        assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["import", str(same), str(inner)])
    assert r.exit_code == 2 and "already exists (use --overwrite)" in r.output, r.output
    # ... but not a store inside a trial store's zarr group (the second review)
    r = CliRunner().invoke(cli, ["import", str(out), str(out / "inner.zarr")])
    assert r.exit_code == 2 and "lies inside the trial store being imported" in r.output, r.output
    assert not (out / "inner.zarr").exists()


def test_calibration_for_a_recording_that_takes_none_is_refused(recordings, tmp_path: Path, cli) -> None:
    """The bad-input review: `import --calibration FILE` was ignored without a word for frame
    folders, bags and trial stores (only Azure MKV reads it)."""
    fd = recordings["frame-dir"][0]
    cal = tmp_path / "calibration.json"
    cal.write_text("{}")
    r = CliRunner().invoke(cli, ["import", str(fd), str(tmp_path / "o.zarr"), "--calibration", str(cal)])
    assert r.exit_code == 2 and "only Azure Kinect MKV recordings take a calibration file" in r.output, r.output
    assert "frame-dir recording" in r.output and not (tmp_path / "o.zarr").exists()
