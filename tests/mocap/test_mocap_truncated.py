"""Motion files cut short that were read as whole: a C3D cut before its data section (ezc3d read
garbage for every frame, refused as 'the markers span 0 m ... are the units those of the
coordinates?', or failed with "Data::frame method is trying to access the frame 0"), and a TRC cut
at a cell boundary of its last row (read as a row leaving out its trailing markers)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kg_mocap_files import NAMES, T, c3d, trc_lines  # type: ignore[import-not-found]
from kinegait.stages.common.mocap_io import MotionFileError, load_motion


def test_c3d_cut_before_its_data_is_refused_as_truncated(tmp_path: Path) -> None:
    data = c3d(tmp_path / "w.c3d").read_bytes()
    start = (int.from_bytes(data[16:18], "little") - 1) * 512  # the header's data-start block
    assert load_motion(tmp_path / "w.c3d").n_frames == T
    for cut in (start - 400, start):  # inside the parameters; at the data's first byte
        f = tmp_path / f"cut{cut}.c3d"
        f.write_bytes(data[:cut])
        with pytest.raises(MotionFileError, match=rf"cut{cut}\.c3d: the file ends at byte {cut}, before its data "
                                                  rf"section \(byte {start}, from the header\): truncated file\?"):
            load_motion(f)
    f = tmp_path / "mid.c3d"  # inside the data: the frames check names it
    f.write_bytes(data[:start + 200])
    with pytest.raises(MotionFileError, match=r"mid\.c3d: the file holds 2 of the 8 frames its header announces"):
        load_motion(f)


def _trc_text(path: Path, num_frames: str = str(T)) -> str:
    return "\n".join(trc_lines(path, num_frames=num_frames)) + "\n"


@pytest.mark.parametrize("num_frames", [str(T), ""])
def test_trc_cut_inside_its_last_row(tmp_path: Path, num_frames: str) -> None:
    f = tmp_path / "w.trc"
    text = _trc_text(f, num_frames)
    last = text.rstrip("\n").rsplit("\n", 1)[1]
    cells = last.split("\t")
    at_marker = "\t".join(cells[:2 + 3 * 4])  # after marker 4's Z: a row leaving out two markers
    f.write_text(text[:len(text) - len(last) - 1] + at_marker)
    # at a marker boundary, the two markers it leaves out seen in the row before: cut (a complete file leaves
    # out only markers missing there too: tests/mocap/test_mocap_time_and_axes.py)
    with pytest.raises(MotionFileError, match=r"w\.trc: line 14: the file ends inside this row \(14 of 20 cells, no "
                                              r"end of line, and the markers it leaves out are in the row before\): "
                                              r"truncated file\?"):
        load_motion(f)
    f.write_text(text[:len(text) - len(last) - 1] + at_marker + "\t1.5")  # inside marker 5
    with pytest.raises(MotionFileError, match=r"w\.trc: line 14: marker 'LKNE' has 1 of its X/Y/Z values .*the file "
                                              r"ends inside this line: truncated file\?"):
        load_motion(f)
    # the same short row ended by a newline is a row that leaves its trailing markers out
    f.write_text(text[:len(text) - len(last) - 1] + at_marker + "\n")
    m = load_motion(f)
    assert m.n_frames == T and np.isnan(m.positions_m[-1, 4:]).all() and np.isfinite(m.positions_m[-1, :4]).all()
    # and a whole last row without a final newline reads
    f.write_text(text.rstrip("\n"))
    assert load_motion(f).n_frames == T


def test_trc_header_naming_more_markers_than_any_row_has_is_refused(tmp_path: Path) -> None:
    """Every row read as one leaving out its trailing markers: the header's last markers were NaN throughout,
    unsaid (a header of another trial's marker set)."""
    f = tmp_path / "w.trc"
    lines = _trc_text(f).splitlines()
    lines[2] = lines[2].replace(f"\t{len(NAMES)}\tmm", f"\t{len(NAMES) + 2}\tmm")
    lines[3] += "\tRHEE\t\t\tLHEE\t\t"
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(MotionFileError, match=r"w\.trc: line 4: 8 marker names \(NumMarkers 8\), but no data row has a "
                                              r"cell for the last 2 \(RHEE, LHEE\): rows have at most 20 of 26 cells"):
        load_motion(f)
    # one row with the last marker's (empty) cells: a marker never seen, as OpenSim writes it
    cells = lines[9].split("\t")
    lines[9] = "\t".join([*cells, "", "", "", "", "", ""])
    f.write_text("\n".join(lines) + "\n")
    m = load_motion(f)
    assert m.names[-2:] == ["RHEE", "LHEE"] and np.isnan(m.positions_m[:, -2:]).all()
