"""A trial store whose attributes or frame arrays' metadata are wrong is refused with the file and
key, at planning (no traceback, no output folder) or when its frames are read (the trial fails)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kinegait.cohort import CohortError, TrialInput
from kinegait.runner import plan_trials
from kinegait.spec import pipeline_from_dict
from kinegait.store import StoreError, TrialStore
from kinegait.trial import TrialInfo

N = 12


def _store(path: Path) -> Path:
    with TrialStore.create(path, TrialInfo(trial_id=path.stem)) as s:
        s.frames_writer(24, 40).append(np.ones((N, 24, 40), np.uint16), np.ones((N, 24, 40), np.uint16),
                                       np.arange(N, dtype=np.int64) * 33333)
    return path


def _edit(path: Path, edit) -> None:
    f = path / "zarr.json"
    meta = json.loads(f.read_text())
    edit(meta)
    f.write_text(json.dumps(meta))


def _pipeline():
    return pipeline_from_dict({"kinegait": 1, "name": "p", "stages": {"source": {"use": "trial-store"}}})


def test_bad_attribute_names_the_key_and_is_a_planning_error(tmp_path: Path) -> None:
    st = _store(tmp_path / "t.zarr")
    _edit(st, lambda m: m["attributes"]["kinegait"]["intrinsics"].__setitem__("fx", "abc"))
    with pytest.raises(StoreError, match=r"t\.zarr/zarr\.json: attribute kinegait\.intrinsics\.fx: .*got 'abc'"):
        TrialStore.open(st)
    # was a StoreError raised through the CLI as a traceback
    with pytest.raises(CohortError, match=r"t\.zarr/zarr\.json: attribute kinegait\.intrinsics\.fx"):
        plan_trials(_pipeline(), [TrialInput(str(st))], tmp_path / "out")


def test_store_with_frames_but_no_intrinsics_is_refused(tmp_path: Path) -> None:
    """Every writer stores the intrinsics; a store whose attributes lost them was projected with the
    factory defaults without a word (the bad-input audit's case)."""
    st = _store(tmp_path / "t.zarr")
    _edit(st, lambda m: m["attributes"]["kinegait"].pop("intrinsics"))
    with pytest.raises(StoreError, match=r"t\.zarr/zarr\.json: attribute kinegait\.intrinsics is missing"):
        TrialStore.open(st)
    with TrialStore.create(tmp_path / "m.zarr", TrialInfo(trial_id="m")):
        pass  # no frames (a motion-capture store): no camera, nothing to check
    _edit(tmp_path / "m.zarr", lambda m: m["attributes"]["kinegait"].pop("intrinsics"))
    assert TrialStore.open(tmp_path / "m.zarr").info.trial_id == "m"


def test_missing_attribute_or_bad_format_version_says_so(tmp_path: Path) -> None:
    """A missing key is named as missing (the message quoted the whole attribute dict as its
    "input"); a format_version that is not an integer is refused by name, not with a ValueError."""
    st = _store(tmp_path / "t.zarr")
    _edit(st, lambda m: m["attributes"]["kinegait"].pop("trial_id"))
    with pytest.raises(StoreError, match=r"t\.zarr/zarr\.json: attribute kinegait\.trial_id is missing$"):
        TrialStore.open(st)
    st2 = _store(tmp_path / "u.zarr")
    _edit(st2, lambda m: m["attributes"]["kinegait"].__setitem__("format_version", "abc"))
    with pytest.raises(StoreError, match=r"u\.zarr/zarr\.json: attribute kinegait\.format_version: 'abc', expected an integer"):
        TrialStore.open(st2)


@pytest.mark.parametrize("key", ["frame_rate_hz", "depth_unit_mm"])
def test_non_positive_rate_or_unit_is_refused(tmp_path: Path, key: str) -> None:
    st = _store(tmp_path / "t.zarr")
    _edit(st, lambda m: m["attributes"]["kinegait"].__setitem__(key, -3))
    with pytest.raises(StoreError, match=rf"zarr\.json: attribute kinegait\.{key}: -3\.0, expected a positive"):
        TrialStore.open(st)


def _edit_array(st: Path, name: str, **changes) -> None:
    f = st / "frames" / name / "zarr.json"
    meta = json.loads(f.read_text())
    meta.update(changes)
    f.write_text(json.dumps(meta))


def test_frame_arrays_of_different_lengths_name_the_arrays(tmp_path: Path) -> None:
    st = _store(tmp_path / "t.zarr")
    _edit_array(st, "ir", shape=[N - 4, 24, 40])
    with pytest.raises(StoreError, match=r"frames/ir has shape \(8, 24, 40\) and frames/depth \(12, 24, 40\)"):
        TrialStore.open(st).read_frames()


def test_frames_and_timestamps_of_different_lengths(tmp_path: Path) -> None:
    st = _store(tmp_path / "t.zarr")
    for name in ("ir", "depth"):
        _edit_array(st, name, shape=[N - 4, 24, 40])
    with pytest.raises(StoreError, match=r"hold 8 frames, frames/timestamp_us 12 timestamps"):
        TrialStore.open(st).read_frames()


@pytest.mark.parametrize(("name", "dtype", "msg"), [
    ("depth", "float32", r"frames/depth/zarr\.json: data type float32, expected uint16"),
    ("timestamp_us", "float64", r"frames/timestamp_us/zarr\.json: float64 array of shape \(12,\), expected int64"),
])
def test_wrong_dtype_names_the_array(tmp_path: Path, name: str, dtype: str, msg: str) -> None:
    st = _store(tmp_path / "t.zarr")
    _edit_array(st, name, data_type=dtype)
    with pytest.raises(StoreError, match=msg):
        TrialStore.open(st).read_frames()
