"""A TRC data row of the wrong length is refused with its line, not cut, padded or shifted."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.mocap_io import MotionFileError, load_motion


def _trc(path: Path, n_frames: int = 6, names: tuple[str, ...] = ("A", "B", "C")) -> list[str]:
    """A small mm TRC at 100 Hz with every marker seen; returns its lines."""
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"100\t100\t{n_frames}\t{len(names)}\tmm\t100\t1\t{n_frames}",
        "Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t",
        "\t\t" + "\t".join(f"{a}{i + 1}" for i in range(len(names)) for a in "XYZ"),
        "",
    ]
    for f in range(n_frames):
        vals = [f"{100.0 * f + 10 * j + k + 1:.3f}" for j in range(len(names)) for k in range(3)]
        lines.append(f"{f + 1}\t{f / 100:.5f}\t" + "\t".join(vals))
    path.write_text("\n".join(lines) + "\n")
    return lines


def test_row_with_extra_cells_names_the_line(tmp_path: Path) -> None:
    f = tmp_path / "extra.trc"
    lines = _trc(f)
    lines[8] += "\t5.0\t6.0"  # line 9: two cells past the last marker's Z
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(MotionFileError, match=r"extra\.trc: line 9: 13 tab-separated cells, expected 11"):
        load_motion(f)


def test_row_cut_inside_a_marker_names_the_line_and_marker(tmp_path: Path) -> None:
    f = tmp_path / "short.trc"
    lines = _trc(f)
    lines[9] = "\t".join(lines[9].split("\t")[:7])  # line 10 ends after marker B's Y
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(MotionFileError, match=r"short\.trc: line 10: marker 'B' has 2 of its X/Y/Z values"):
        load_motion(f)


def test_row_with_a_lost_cell_is_not_shifted(tmp_path: Path) -> None:
    f = tmp_path / "lost.trc"
    lines = _trc(f)
    cells = lines[7].split("\t")
    del cells[3]  # line 8: marker A's Y gone, every later value one column early
    lines[7] = "\t".join(cells)
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(MotionFileError, match=r"lost\.trc: line 8: marker 'C' has 2 of its X/Y/Z values"):
        load_motion(f)


def test_trailing_missing_markers_and_empty_triples_still_read(tmp_path: Path) -> None:
    f = tmp_path / "ok.trc"
    lines = _trc(f)
    lines[7] = "\t".join(lines[7].split("\t")[:8])  # marker C left out at the row's end
    cells = lines[8].split("\t")
    cells[5:8] = ["", "", ""]  # marker B empty in the middle
    lines[8] = "\t".join(cells) + "\t"
    f.write_text("\n".join(lines) + "\n")
    m = load_motion(f)
    assert m.positions_m.shape == (6, 3, 3)
    assert np.isnan(m.positions_m[1, 2]).all() and np.isfinite(m.positions_m[1, :2]).all()
    assert np.isnan(m.positions_m[2, 1]).all() and np.isfinite(m.positions_m[2, [0, 2]]).all()
    np.testing.assert_allclose(m.positions_m[3, 2], [0.321, 0.322, 0.323])


def test_swapped_extensions_say_what_the_file_is(tmp_path: Path) -> None:
    trc = tmp_path / "walk.c3d"
    _trc(trc)  # a TRC named .c3d
    with pytest.raises(MotionFileError, match=r"walk\.c3d: cannot read C3D .*\(it is a TRC text file: rename it \.trc\)"):
        load_motion(trc)
    c3d = tmp_path / "walk.trc"
    c3d.write_bytes(b"\x02\x50" + bytes(range(128, 256)) * 4)  # a C3D's first bytes, then binary
    with pytest.raises(MotionFileError, match=r"walk\.trc: not a TRC text file \(a C3D file: rename it \.c3d"):
        load_motion(c3d)


def test_file_without_any_marker_position_says_so(tmp_path: Path) -> None:
    from kinegait.stages.common.mocap_io import map_to_model

    f = tmp_path / "blank.trc"
    lines = _trc(f, names=("R_HEE", "L_HEE", "R_TOE"))
    lines[6:] = ["\t".join(ln.split("\t")[:2]) for ln in lines[6:]]  # every marker left out of every row
    f.write_text("\n".join(lines) + "\n")
    # was "no shipped marker map matches its markers (R_HEE, L_HEE, R_TOE ...)": the names are the model's own
    with pytest.raises(MotionFileError, match=r"blank\.trc: no marker has a position in any of its 6 frames"):
        map_to_model(load_motion(f))


@pytest.mark.parametrize(("data", "what"), [(b"", "empty"), (b"garbage", "something else, or damaged")])
def test_npz_that_is_not_a_zip_says_so(tmp_path: Path, data: bytes, what: str) -> None:
    f = tmp_path / "walk.npz"
    f.write_bytes(data)  # numpy said "This file contains pickled (object) data"
    with pytest.raises(MotionFileError, match=rf"walk\.npz: not an npz file \(an npz is a zip archive; this file is {what}\)"):
        load_motion(f)


def test_npz_that_cannot_be_read_says_so(tmp_path: Path) -> None:
    """A read error is not reported as "not an npz file (... empty)" (the byte check swallowed it)."""
    mem = Path("/proc/self/mem")
    if not mem.exists():
        pytest.skip("needs Linux's /proc/self/mem (a file whose first read fails)")
    f = tmp_path / "walk.npz"
    f.symlink_to(mem)  # reading offset 0 raises EIO, as a damaged disk or a permission error would
    with pytest.raises(MotionFileError, match=r"walk\.npz: cannot read npz: .*Errno"):
        load_motion(f)


def test_binary_marker_map_names_the_map(tmp_path: Path) -> None:
    from kinegait.stages.common.mocap_io import load_marker_map

    f = tmp_path / "map.yaml"
    f.write_bytes(b"\x02\x50\x0e\x00\x80\xbf")  # the run's error named the trial, with a bare UnicodeDecodeError
    with pytest.raises(MotionFileError, match=r"map\.yaml: not a marker map: not a UTF-8 text file"):
        load_marker_map(f)


def test_binary_sim_description_names_the_file(tmp_path: Path) -> None:
    from kinegait.stages.source.simulated import SimSpecError, read_sim_spec

    f = tmp_path / "walk.sim.yaml"
    f.write_bytes(b"\x02\x50\x0e\x00\x80\xbf")
    with pytest.raises(SimSpecError, match=r"walk\.sim\.yaml: cannot read trial description: 'utf-8' codec"):
        read_sim_spec(f)
