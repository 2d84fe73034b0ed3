"""A damaged mocap/ group of a trial store is refused naming the store and the array, not left to
a stage's bare KeyError or IndexError."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.common.mocap_io import MODEL_MARKERS
from kinegait.stages.source.mocap import MocapSource

from kinegait.stage import StageContext
from kinegait.store import StoreError, TrialStore
from kinegait.trial import TrialInfo

T = 20


def _store(tmp_path: Path) -> Path:
    """A mocap trial store of a 100 Hz TRC with the model's own 14 markers."""
    trc = tmp_path / "walk.trc"
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{trc.name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits",
             f"100\t100\t{T}\t{len(MODEL_MARKERS)}\tmm",
             "Frame#\tTime\t" + "\t\t\t".join(MODEL_MARKERS), "", ""]
    for f in range(T):
        vals = [f"{10.0 * f + j:.1f}\t{500.0 - 30 * j:.1f}\t{100.0 * (j % 7 > 3):.1f}" for j in range(len(MODEL_MARKERS))]
        lines.append(f"{f + 1}\t{f / 100:.2f}\t" + "\t".join(vals))
    trc.write_text("\n".join(lines) + "\n")
    info = TrialInfo(trial_id="walk")
    with TrialStore.create(tmp_path / "walk.zarr", info) as st:
        MocapSource().materialize(StageContext(trial=info), str(trc), st)
    return tmp_path / "walk.zarr"


def test_intact_store_loads(tmp_path: Path) -> None:
    m = MocapSource().load(TrialStore.open(_store(tmp_path)))["markers"]
    assert m.position_m.shape == (T, 14, 3) and np.isfinite(m.position_m).all()


def test_missing_array_names_it(tmp_path: Path) -> None:
    st = _store(tmp_path)
    shutil.rmtree(st / "mocap" / "position_m")
    with pytest.raises(StoreError, match=r"walk\.zarr: mocap/position_m is missing: the store is damaged"):
        MocapSource().load(TrialStore.open(st))


@pytest.mark.parametrize(("array", "shape"), [("position_m", [T, 10, 3]), ("time_s", [T - 5])])
def test_wrong_shape_names_both_arrays(tmp_path: Path, array: str, shape: list[int]) -> None:
    st = _store(tmp_path)
    f = st / "mocap" / array / "zarr.json"
    meta = json.loads(f.read_text())
    meta["shape"] = shape
    f.write_text(json.dumps(meta))
    with pytest.raises(StoreError, match=r"walk\.zarr: mocap/position_m has shape .* expected \(frames, 14, 3\)"):
        MocapSource().load(TrialStore.open(st))
