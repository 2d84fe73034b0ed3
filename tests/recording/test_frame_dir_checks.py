"""Frame directories: a misspelt meta.json field and repeated timestamps are refused with the file
and line, not read with a default frame rate or zero time steps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.recording import RecordingError
from kinegait.stages.source.frame_dir import FrameDirReader, write_frame_dir


def _dir(tmp_path: Path, n: int = 4) -> Path:
    ir = np.full((n, 8, 10), 100, np.uint16)
    return write_frame_dir(tmp_path / "rec", ir, ir.copy(), np.arange(n) * 33333)


def test_misspelt_meta_field_says_did_you_mean(tmp_path: Path) -> None:
    d = _dir(tmp_path)
    meta = json.loads((d / "meta.json").read_text())
    meta["frame_rate"] = 15.0  # was kept as a detail, and the recording read at the default 30 Hz
    meta["operator"] = "J. Doe"  # an unrelated extra field stays allowed
    (d / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match=r"rec/meta\.json: field 'frame_rate': did you mean 'frame_rate_hz'\?"):
        _ = FrameDirReader(d).meta
    del meta["frame_rate"]
    (d / "meta.json").write_text(json.dumps(meta))
    assert FrameDirReader(d).meta.frame_rate_hz == 30.0


def test_field_names_with_a_suffix_are_details_not_typos(tmp_path: Path) -> None:
    """A known field's name plus a suffix (a sensor's serial, an extra intrinsics block) is kept as a
    detail: the did-you-mean check (cutoff 0.8) had refused sensor_id as 'sensor' and imports that
    worked before failed."""
    d = _dir(tmp_path)
    meta = json.loads((d / "meta.json").read_text())
    meta.update({"sensor_id": "007418", "sensor_fw": "1.2", "intrinsics_ir": {"fx": 365.0}, "height_px": 8})
    (d / "meta.json").write_text(json.dumps(meta))
    assert FrameDirReader(d).meta.frame_rate_hz == 30.0


@pytest.mark.parametrize("ts2", [33333, 20000])
def test_repeated_or_backwards_timestamp_names_the_csv_lines(tmp_path: Path, ts2: int) -> None:
    d = _dir(tmp_path)
    rows = (d / "timestamps.csv").read_text().splitlines()
    rows[3] = f"2,{ts2}"  # line 4: frame 2 at frame 1's time (or before it)
    (d / "timestamps.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(RecordingError, match=rf"timestamps\.csv: line 4: frame 2 at {ts2} us is not after frame 1 "
                                              r"\(line 3, 33333 us\)"):
        _ = FrameDirReader(d).timestamps_us
