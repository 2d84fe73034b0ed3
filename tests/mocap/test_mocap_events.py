"""Reference events and units a motion file gets wrong: a C3D EVENT:TIMES that is not (2, events)
(numpy's "cannot reshape array of size 3", naming no file), an event at NaN s in a C3D or npz (kept
as a reference event at NaN), and a blank POINT:UNITS (an IndexError; now the C3D default, mm)."""

from __future__ import annotations

import json
from pathlib import Path

import ezc3d
import numpy as np
import pytest
from kg_mocap_files import NAMES, c3d, pos_m  # type: ignore[import-not-found]
from kinegait.stages.common.mocap_io import MotionFileError, load_motion


def _c3d(path: Path, times: object = None, units: str = "mm") -> Path:
    return c3d(path, units=units, times=times)


def test_c3d_events_read(tmp_path: Path) -> None:
    m = load_motion(_c3d(tmp_path / "w.c3d", np.array([[0.0, 0.0], [0.02, 0.05]])))
    assert [e["time_s"] for e in m.events] == pytest.approx([0.02, 0.05])


def test_c3d_one_event_stored_flat_is_read(tmp_path: Path) -> None:
    """The second review: one event's TIMES written as the list [min, s] has dims [2]; 4193efb read it (the
    refusal of other shapes had refused it)."""
    f = c3d(tmp_path / "w.c3d", times=[0.0, 0.02], n_events=1)
    assert np.asarray(ezc3d.c3d(str(f))["parameters"]["EVENT"]["TIMES"]["value"]).shape == (2,)
    assert [(e["side"], e["kind"], e["time_s"]) for e in load_motion(f).events] == [("R", "heel_strike",
                                                                                    pytest.approx(0.02))]


def test_c3d_event_times_not_two_rows_are_refused(tmp_path: Path) -> None:
    with pytest.raises(MotionFileError, match=r"w\.c3d: EVENT:TIMES has shape \(3,\), expected \(2, events\)"):
        load_motion(_c3d(tmp_path / "w.c3d", [0.0, 0.02, 0.05]))


def test_c3d_event_at_nan_is_refused(tmp_path: Path) -> None:
    with pytest.raises(MotionFileError, match=r"w\.c3d: EVENT:TIMES: the Right Foot Strike event is at 0 min nan s, "
                                              r"expected a finite time"):
        load_motion(_c3d(tmp_path / "w.c3d", np.array([[0.0, 0.0], [0.02, np.nan]])))


def test_npz_event_at_nan_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "w.npz"
    ev = np.array([("R", "heel_strike", 0.01), ("L", "toe_off", np.nan)],
                  dtype=[("side", "U1"), ("kind", "U16"), ("time_s", "f8")])
    np.savez(f, markers=pos_m(), marker_names=np.array(NAMES), rate_hz=np.array(100.0), events=ev,
             meta_json=np.array(json.dumps({"vertical_axis": "+Z"})))
    with pytest.raises(MotionFileError, match=r"w\.npz: events: the L toe_off event is at nan s, expected a finite time"):
        load_motion(f)


def test_c3d_blank_units_are_millimetres(tmp_path: Path) -> None:
    m = load_motion(_c3d(tmp_path / "w.c3d", units=""))
    assert m.meta["original_units"] == "mm" and np.allclose(m.positions_m, pos_m())


def test_target_rate_that_leaves_one_frame_is_refused(tmp_path: Path) -> None:
    """target_rate_hz 0.05 (a period in s given for a rate) resampled the 0.07 s capture to one frame and wrote it."""
    from kinegait.stages.source.mocap import MocapSource

    from kinegait.stage import StageContext
    from kinegait.store import TrialStore
    from kinegait.trial import TrialInfo

    src = _c3d(tmp_path / "w.c3d")
    info = TrialInfo(trial_id="x")
    with pytest.raises(ValueError, match=r"w\.c3d: target_rate_hz 0\.05 Hz leaves 1 frame of the 0\.07 s capture"), \
            TrialStore.create(tmp_path / "x.zarr", info) as st:
        MocapSource({"target_rate_hz": 0.05}).materialize(StageContext(trial=info), str(src), st)
    assert not (tmp_path / "x.zarr").exists()
