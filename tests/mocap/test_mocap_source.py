"""mocap source: store layout, truth, load(), errors; mocap.yaml end to end on a real trial."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from kinegait.stages.source.mocap import MocapSource, downsample

from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.trial import TrialInfo

REPO = Path(__file__).resolve().parents[2]


def test_downsample_keeps_gaps() -> None:
    t = np.arange(100) / 100.0
    pos = np.zeros((100, 1, 3))
    pos[:, 0, 0] = t
    pos[40:50, 0] = np.nan
    t2, p2 = downsample(t, pos, 30.0)
    assert t2[1] == pytest.approx(1 / 30)
    np.testing.assert_allclose(p2[np.isfinite(p2[:, 0, 0]), 0, 0], t2[np.isfinite(p2[:, 0, 0])], atol=1e-12)
    assert np.isnan(p2[(t2 > 0.39) & (t2 < 0.5), 0, 0]).all()


def test_accepts() -> None:
    assert MocapSource.accepts(str(REPO / "pyproject.toml")) is False
    assert MocapSource.accepts("/nonexistent/file.c3d") is False


def test_bad_file_names_the_file(tmp_path) -> None:
    bad = tmp_path / "broken.c3d"
    bad.write_bytes(b"not a c3d file")
    info = TrialInfo(trial_id="x")
    with pytest.raises(ValueError, match=r"broken\.c3d"), TrialStore.create(tmp_path / "x.zarr", info) as st:
        MocapSource().materialize(StageContext(trial=info), str(bad), st)
    assert not (tmp_path / "x.zarr").exists()  # nothing half-written


def test_materialize_and_load_real_trial(realgait_dir, tmp_path) -> None:
    src = realgait_dir / "c3dorg" / "s09_PlugInC3D.npz"
    info = TrialInfo(trial_id="s09")
    with TrialStore.create(tmp_path / "s09.zarr", info) as st:
        MocapSource().materialize(StageContext(trial=info), str(src), st)
    store = TrialStore.open(tmp_path / "s09.zarr")
    assert store.info.sensor == "mocap" and store.info.frame_rate_hz == 60.0
    truth = store.root["truth"].attrs
    assert {e["kind"] for e in truth["events"]} == {"heel_strike", "toe_off"}
    assert store.root["truth"]["knee_ref_deg"].shape[1] == 2
    m = MocapSource().load(store)["markers"]
    assert m.frame == "lab" and m.vertical_axis == "+Z" and len(m.labels) == 14
    assert m.position_m.shape == (281, 14, 3)
    assert np.isfinite(m.position_m[:, m.labels.index("R_HEE")]).mean() > 0.5


@pytest.mark.slow
def test_mocap_pipeline_end_to_end(realgait_dir, tmp_path) -> None:
    from kinegait.cohort import TrialInput
    from kinegait.runner import RunOptions, run_pipeline
    from kinegait.spec import load_pipeline

    pipe = load_pipeline(REPO / "pipelines" / "mocap.yaml")
    src = realgait_dir / "opencap" / "subject4_walkingTS1.npz"
    res = run_pipeline(pipe, [TrialInput(str(src))], RunOptions(out_dir=tmp_path))
    assert not res.failures, res.failures
    rep = json.loads((tmp_path / "subject4_walkingTS1" / "gait.json").read_text())
    truth = {(e["side"], e["kind"]): e["time_s"] for e in
             TrialStore.open(tmp_path / "subject4_walkingTS1.zarr").root["truth"].attrs["events"] if e["time_s"] > 0.1}
    for (side, kind), t in truth.items():
        got = [e["time_s"] for e in rep["events"] if e["side"] == side and e["kind"] == kind]
        assert got and min(abs(np.array(got) - t)) < 0.03
    assert (tmp_path / "cohort_summary.csv").is_file()
    assert (tmp_path / "subject4_walkingTS1" / "trajectories.c3d").is_file()
