"""Motion files with values no stage can use are refused with the file, line or frame and what was
expected: a TRC DataRate of 0, -30, nan or inf (0 and -30 left a store at that rate in --out, nan
and inf an "SVD did not converge"), a Time of nan, an infinite coordinate (read as a position: the
run finished), coordinates in units other than the header's (Units m on millimetres ran to figures
1000 times too large), an npz rate that is not one finite rate, an npz axis or events that are
not what the realgait layout holds (a bare ValueError or IndexError naming no file). A store with
such a frame rate is never published, whoever writes it."""

from __future__ import annotations

import json
from pathlib import Path

import ezc3d
import numpy as np
import pytest
from kg_mocap_files import NAMES, T, pos_m, trc_lines, write_lines  # type: ignore[import-not-found]
from kinegait.stages.common.mocap_io import MotionFileError, load_motion

from kinegait.store import StoreError, TrialStore
from kinegait.trial import TrialInfo


def _trc_lines(path: Path, rate: str = "100", units: str = "mm", scale: float = 1000.0) -> list[str]:
    return trc_lines(path, rate=rate, units=units, scale=scale)


def _write(path: Path, lines: list[str]) -> Path:
    return write_lines(path, lines)


def test_good_trc_loads(tmp_path: Path) -> None:
    m = load_motion(_write(tmp_path / "w.trc", _trc_lines(tmp_path / "w.trc")))
    assert m.rate_hz == 100.0 and np.allclose(m.positions_m, pos_m())


@pytest.mark.parametrize("rate", ["0", "-30", "nan", "inf"])
def test_trc_data_rate_that_is_no_rate_names_line_3(tmp_path: Path, rate: str) -> None:
    f = _write(tmp_path / "w.trc", _trc_lines(tmp_path / "w.trc", rate=rate))
    with pytest.raises(MotionFileError, match=r"w\.trc: line 3: DataRate is .*, expected a positive rate in Hz"):
        load_motion(f)


def test_trc_nan_time_and_infinite_coordinate_name_the_line(tmp_path: Path) -> None:
    f = tmp_path / "w.trc"
    lines = _trc_lines(f)
    cells = lines[8].split("\t")
    cells[1] = "nan"
    _write(f, [*lines[:8], "\t".join(cells), *lines[9:]])
    with pytest.raises(MotionFileError, match=r"w\.trc: line 9: Time is 'nan', expected a finite time in s"):
        load_motion(f)
    cells = lines[9].split("\t")
    cells[5:8] = ["inf", "-inf", "inf"]  # marker 2 (RKNE)
    _write(f, [*lines[:9], "\t".join(cells), *lines[10:]])
    with pytest.raises(MotionFileError, match=r"w\.trc: line 10: marker 'RKNE' has an infinite coordinate"):
        load_motion(f)


def test_trc_units_that_are_not_the_coordinates_are_refused(tmp_path: Path) -> None:
    f = _write(tmp_path / "mm_as_m.trc", _trc_lines(tmp_path / "mm_as_m.trc", units="m"))
    with pytest.raises(MotionFileError, match=r"mm_as_m\.trc: the markers span 870 m within a frame .* read as 'm'"):
        load_motion(f)
    f = _write(tmp_path / "m_as_mm.trc", _trc_lines(tmp_path / "m_as_mm.trc", units="mm", scale=1.0))
    with pytest.raises(MotionFileError, match=r"m_as_mm\.trc: the markers span 0\.00087 m within a frame"):
        load_motion(f)
    assert load_motion(_write(tmp_path / "m.trc", _trc_lines(tmp_path / "m.trc", units="m", scale=1.0))).n_frames == T


def test_c3d_infinite_point_names_frame_and_marker(tmp_path: Path) -> None:
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(NAMES)
    pts = np.ones((4, len(NAMES), T))
    pts[:3] = np.transpose(pos_m() * 1000.0, (2, 1, 0))
    pts[1, 4, 5] = np.inf  # LKNE's Y in frame 6
    c["data"]["points"] = pts
    c.add_parameter("POINT", "UNITS", ["mm"])
    c.write(str(tmp_path / "w.c3d"))
    with pytest.raises(MotionFileError, match=r"w\.c3d: frame 6, marker 'LKNE': an infinite coordinate"):
        load_motion(tmp_path / "w.c3d")


def _npz(path: Path, **changes) -> Path:
    d = {"markers": pos_m(), "marker_names": np.array(NAMES), "rate_hz": np.array(100.0),
         "events": np.array([("R", "heel_strike", 0.01)], dtype=[("side", "U1"), ("kind", "U16"), ("time_s", "f8")]),
         "meta_json": np.array(json.dumps({"vertical_axis": "+Z"}))}
    d.update(changes)
    np.savez(path, **d)
    return path


@pytest.mark.parametrize(("changes", "message"), [
    ({"rate_hz": np.array(0.0)}, r"rate_hz is 0, expected a positive rate in Hz"),
    ({"rate_hz": np.array(np.nan)}, r"rate_hz is nan, expected a positive rate in Hz"),
    ({"rate_hz": np.array([100.0, 200.0])}, r"rate_hz is \[100\.0, 200\.0\], expected one rate in Hz"),
    ({"meta_json": np.array(json.dumps({"vertical_axis": "up"}))}, r"meta_json: not a signed axis: 'up'"),
    ({"events": np.array([1, 2, 3])}, r"events is not a list of \(side, kind, time_s\) records"),
])
def test_npz_values_not_of_the_realgait_layout_name_the_file(tmp_path: Path, changes: dict, message: str) -> None:
    assert load_motion(_npz(tmp_path / "good.npz")).rate_hz == 100.0
    with pytest.raises(MotionFileError, match=r"w\.npz: " + message):
        load_motion(_npz(tmp_path / "w.npz", **changes))


@pytest.mark.parametrize("rate", [0.0, float("inf")])
def test_store_with_a_rate_no_stage_can_use_is_not_published(tmp_path: Path, rate: float) -> None:
    """The mocap source's store at DataRate 0 was published into --out, where a later run could not open it."""
    with pytest.raises(StoreError, match=r"t\.zarr: not written: trial fact frame_rate_hz: .*expected a positive"):
        with TrialStore.create(tmp_path / "t.zarr", TrialInfo(trial_id="t")) as s:
            s.update_info(sensor="mocap", frame_rate_hz=rate)
    assert not (tmp_path / "t.zarr").exists()
    assert not [p for p in tmp_path.rglob("*") if p.is_dir() and p.name.startswith("t.zarr")]


def test_trc_in_a_windows_code_page_is_read_binary_is_refused(tmp_path: Path) -> None:
    """A TRC whose header names a path with an accent, written by a Windows tool in cp1252, was refused as
    'not a TRC text file (a binary file ...)'."""
    f = tmp_path / "w.trc"
    lines = _trc_lines(f)
    lines[0] = "PathFileType\t4\t(X/Y/Z)\tC:\\Users\\José\\w.trc"
    f.write_bytes(("\r\n".join(lines) + "\r\n").encode("cp1252"))
    m = load_motion(f)
    assert m.meta["text_encoding"] == "cp1252" and np.allclose(m.positions_m, pos_m())
    f.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    with pytest.raises(MotionFileError, match=r"w\.trc: not a TRC text file \(a binary file"):
        load_motion(f)
