"""Motion files the readers took without a word: a TRC whose Time column goes back or repeats (read in
file order with only a note) is refused with its line and both times, and what its Frame# column says
(a repeating Time while Frame# rises by one on every row is placed by Frame#, noted);
a TRC with two bad values names the first bad line (an infinite coordinate was named after a later
row's bad Time); a C3D whose POINT:Y_SCREEN / X_SCREEN is not a signed axis, or whose two screen
axes lie on one lab axis, is refused (its axes were guessed)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from kg_mocap_files import NAMES, T, c3d, pos_m, trc_lines, write_lines  # type: ignore[import-not-found]
from kinegait.stages.common.mocap_io import MotionFileError, load_motion


def _trc(path: Path, edit: dict[int, dict[int, str]] | None = None) -> Path:
    """A 100 Hz mm TRC of T rows (data on lines 7..); ``edit`` = {line: {cell: text}}."""
    return write_lines(path, trc_lines(path, edit=edit))


def test_good_trc_loads(tmp_path: Path) -> None:
    m = load_motion(_trc(tmp_path / "w.trc"))
    assert m.n_frames == T and "time_column" not in m.meta and np.allclose(m.positions_m, pos_m())


def test_time_going_back_names_line_times_and_the_wrong_column(tmp_path: Path) -> None:
    # line 11 (frame 5) at 0.005 s after line 10's 0.03 s; Frame# goes on 4 -> 5: the Time is wrong
    f = _trc(tmp_path / "back.trc", {11: {1: "0.00500"}})
    with pytest.raises(MotionFileError, match=r"back\.trc: line 11: Time 0\.005 s is before line 10's 0\.03 s; "
                                              r"expected times increasing .*Frame# goes on from 4 to 5: the Time "
                                              r"column is wrong"):
        load_motion(f)
    # Frame# restarting with the Time: two captures run together
    f = _trc(tmp_path / "cat.trc", {11: {0: "1", 1: "0.00000"}})
    with pytest.raises(MotionFileError, match=r"cat\.trc: line 11: Time 0 s is before line 10's 0\.03 s.*Frame# goes "
                                              r"back too, from 4 to 1: two captures in one file"):
        load_motion(f)
    # no Frame# to tell: the times alone
    f = _trc(tmp_path / "nof.trc", {10: {0: ""}, 11: {0: "", 1: "0.00500"}})
    with pytest.raises(MotionFileError, match=r"nof\.trc: line 11: Time 0\.005 s is before line 10's 0\.03 s; "
                                              r"expected times increasing row by row \(a corrupt or concatenated "
                                              r"file\)\.$"):
        load_motion(f)


def test_repeated_time_with_consecutive_frames_is_placed_by_frame_number(tmp_path: Path) -> None:
    """The reviewer: a Time column written with too few decimals for its rate (120 Hz at 2 decimals) repeats
    times while Frame# rises by one on every row; refusing it left no way to read the capture. The rows
    are placed by Frame# at DataRate, and the meta says why; where Frame# breaks too it is refused."""
    m = load_motion(_trc(tmp_path / "rep.trc", {9: {1: "0.01000"}}))  # line 9 repeats line 8's 0.01 s
    assert m.n_frames == T and np.allclose(m.positions_m, pos_m())
    assert re.search(r"^ignored: line 9: Time 0\.01 s is the same as line 8's 0\.01 s.*Frame# rises by one",
                     m.meta["time_column"])
    f = _trc(tmp_path / "rep_f.trc", {9: {0: "2", 1: "0.01000"}})  # Frame# repeats too
    with pytest.raises(MotionFileError, match=r"rep_f\.trc: line 9: Time 0\.01 s is the same as line 8's 0\.01 s"):
        load_motion(f)
    f = _trc(tmp_path / "rep_late.trc", {9: {1: "0.01000"}, 12: {0: "9"}})  # Frame# breaks later
    with pytest.raises(MotionFileError, match=r"rep_late\.trc: line 9: Time 0\.01 s is the same as line 8's.* Not "
                                              r"placed by Frame#: it goes from 5 to '9' at line 12\."):
        load_motion(f)  # the third review: the line where Frame# breaks, why the file is refused, was not named


def test_a_column_never_filled_in_is_read_in_order(tmp_path: Path) -> None:
    # one value at the start, then increasing: the first repeat is the bad line (Frame# consecutive: placed by it)
    m = load_motion(_trc(tmp_path / "rep0.trc", {8: {1: "0.00000"}, 9: {1: "0.00000"}}))
    assert m.meta["time_column"].startswith("ignored: line 8: Time 0 s is the same as line 7's 0 s")
    zeros = _trc(tmp_path / "zeros.trc", {line: {1: "0"} for line in range(7, 7 + T)})
    m = load_motion(zeros)
    assert m.n_frames == T and "time_column" in m.meta and np.allclose(m.positions_m, pos_m())


def test_last_row_without_end_of_line_leaving_out_trailing_markers_is_read(tmp_path: Path) -> None:
    """The first review: a complete TRC whose last row leaves out its trailing missing marker (OpenSim writes no
    empty cells for it) and has no final newline was refused as truncated; 4193efb read it. The third: only where
    that marker is missing in the row before too, else a cut inside a number ('500.000' to '50') read as data."""
    last_marker = {line: {c: "" for c in range(2 + 3 * (len(NAMES) - 1), 2 + 3 * len(NAMES))}
                   for line in (6 + T - 1, 6 + T)}  # the last marker missing in the last two rows
    f = tmp_path / "last.trc"
    text = "\n".join(trc_lines(f, edit=last_marker))
    f.write_text(text.rsplit("\t", 3)[0])  # the last row without its (empty) last marker cells, no end of line
    m = load_motion(f)
    assert m.n_frames == T and np.isnan(m.positions_m[-2:, -1]).all()
    assert np.allclose(m.positions_m[:, :-1], pos_m()[:, :-1])
    assert "last 1 markers read as missing" in m.meta["last_row"]
    text = "\n".join(trc_lines(f))  # the marker seen in the row before: the row was cut
    f.write_text(text.rsplit("\t", 3)[0])
    with pytest.raises(MotionFileError, match=r"last\.trc: line 14: the file ends inside this row \(17 of 20 cells, "
                                              r"no end of line, and the markers it leaves out are in the row before\)"):
        load_motion(f)
    f.write_text(text.rsplit("\t", 1)[0])  # cut inside the last marker's X/Y/Z: refused
    with pytest.raises(MotionFileError, match="the file ends inside this line"):
        load_motion(f)


@pytest.mark.parametrize(("later", "cells"), [
    ("Time nan", {1: "nan"}),
    ("a bad number", {4: "abc"}),
    ("a time going back", {1: "0.00100"}),
    ("a marker cut short", {5: ""}),
])
def test_the_first_bad_line_is_named(tmp_path: Path, later: str, cells: dict[int, str]) -> None:
    """An infinite coordinate on line 8 and another bad value on line 11: line 8 is named (it was line 11)."""
    f = _trc(tmp_path / "two.trc", {8: {2: "inf"}, 11: cells})
    with pytest.raises(MotionFileError, match=r"two\.trc: line 8: marker 'RASI' has an infinite coordinate"):
        load_motion(f)
    # the later bad value alone is still refused at its line
    f = _trc(tmp_path / "one.trc", {11: cells})
    with pytest.raises(MotionFileError, match=r"one\.trc: line 11: "):
        load_motion(f)


def test_repeat_refused_after_the_column_goes_on_names_the_repeat_not_a_later_infinity(tmp_path: Path) -> None:
    # Frame# repeats with the Time (else the rows would be placed by Frame# and line 10 be the only fault)
    f = _trc(tmp_path / "rep.trc", {8: {0: "1", 1: "0.00000"}, 10: {3: "-inf"}})
    with pytest.raises(MotionFileError, match=r"rep\.trc: line 8: Time 0 s is the same as line 7's"):
        load_motion(f)
    f = _trc(tmp_path / "rep_ok.trc", {8: {1: "0.00000"}, 10: {3: "-inf"}})
    with pytest.raises(MotionFileError, match=r"rep_ok\.trc: line 10: marker 'RASI' has an infinite coordinate"):
        load_motion(f)


def _c3d(path: Path, **screen: str) -> Path:
    return c3d(path, point=screen)


@pytest.mark.parametrize("value", ["up", "+Q", "+XZ", "+-Z", "ZZ"])
def test_c3d_screen_axis_that_is_no_axis_is_refused(tmp_path: Path, value: str) -> None:
    f = _c3d(tmp_path / "w.c3d", X_SCREEN="+X", Y_SCREEN=value)
    with pytest.raises(MotionFileError, match=rf"w\.c3d: POINT:Y_SCREEN is '{re.escape(value)}', expected a lab axis "
                                              r"such as \+X, -X, \+Y, -Y, \+Z, -Z or 'Z', 'X-' \(mend the parameter.*no "
                                              r"option sets them"):
        load_motion(f)
    f = _c3d(tmp_path / "x.c3d", X_SCREEN=value, Y_SCREEN="+Z")
    with pytest.raises(MotionFileError, match=r"x\.c3d: POINT:X_SCREEN is "):
        load_motion(f)


@pytest.mark.parametrize(("value", "axis"), [("Z", "+Z"), ("Z+", "+Z"), ("z", "+Z"), (" +Z ", "+Z"), ("z-", "-Z"),
                                             ("Y", "+Y")])
def test_c3d_screen_axis_without_sign_or_with_it_after_reads_as_the_axis(tmp_path: Path, value: str,
                                                                         axis: str) -> None:
    """The reviewer: 'Z' and 'Z+' had been read (normalize_axis) before the refusal of other values. The third:
    '-Z' and '+Y' differ from what the markers suggest (+Z), so the parameter is seen to be read."""
    m = load_motion(_c3d(tmp_path / "w.c3d", X_SCREEN="+X", Y_SCREEN=value))
    assert m.vertical_axis == axis


def test_c3d_screen_axes_on_one_lab_axis_are_refused(tmp_path: Path) -> None:
    f = _c3d(tmp_path / "w.c3d", X_SCREEN="-Z", Y_SCREEN="+Z")
    with pytest.raises(MotionFileError, match=r"w\.c3d: POINT:X_SCREEN is '-Z' and POINT:Y_SCREEN '\+Z', expected two "
                                              r"different lab axes"):
        load_motion(f)


def test_c3d_good_blank_and_lower_case_screen_axes_still_read(tmp_path: Path) -> None:
    assert load_motion(_c3d(tmp_path / "a.c3d", X_SCREEN="+X", Y_SCREEN="+Z")).vertical_axis == "+Z"
    assert load_motion(_c3d(tmp_path / "b.c3d", X_SCREEN="+x", Y_SCREEN=" -y ")).meta["vertical_axis_from"] == \
        "POINT:Y_SCREEN"
    m = load_motion(_c3d(tmp_path / "c.c3d", Y_SCREEN=""))  # blank: not given, guessed
    assert m.meta["axes_guessed"] is True and m.vertical_axis == "+Z"
