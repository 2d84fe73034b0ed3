"""trajectories.trc as OpenSim 4 reads it (report-folder 8).

OpenSim's TRCFileAdapter splits a data row at every tab and keeps the text before each tab as a
cell, but the text after the last tab only when it is not empty; it then requires 2 + 3 x
NumMarkers cells per row ("RowLengthMismatch" otherwise), and reads an empty X, Y or Z as a
missing marker. Its own writer ends every value with a tab. kinegait's rows did not: a row whose
last marker (L_TOE, usually the far foot's toe, hidden in many frames) was missing had one cell
too few, and OpenSim refused the whole file at that row.
"""

from __future__ import annotations

import numpy as np
from kinegait.stages.analyze.gait_analysis import GaitAnalysis
from kinegait.stages.common.exporters import to_opensim_frame
from kinegait.stages.common.walker import walker_markers
from kinegait.stages.dispatch.report_folder import ReportFolder

from kinegait.stage import StageContext
from kinegait.trial import TrialInfo

METADATA_KEYS = ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                 "OrigDataStartFrame", "OrigNumFrames"]


def opensim_cells(line: str) -> list[str]:
    """A line's cells as OpenSim 4's FileAdapter::tokenize gives them (delimiters tab and CR; the
    text after the last delimiter only when not empty), each stripped of white space."""
    cells, start = [], 0
    for i, ch in enumerate(line):
        if ch in "\t\r":
            cells.append(line[start:i].strip())
            start = i + 1
    if start < len(line):
        cells.append(line[start:].strip())
    return cells


def read_trc_as_opensim(text: str) -> tuple[dict[str, str], list[str], np.ndarray, np.ndarray]:
    """(metadata, marker names, times, positions (frame, marker, 3) with NaN for missing), raising
    AssertionError where OpenSim 4's TRCFileAdapter::extendRead throws."""
    lines = iter(text.split("\n"))

    def next_cells() -> list[str]:
        for ln in lines:
            cells = opensim_cells(ln)
            if cells:
                return cells
        return []

    header = next(lines)
    assert header.split("\t")[0] == "PathFileType", "MissingHeader"
    keys = [c for c in next_cells() if c]
    assert keys == METADATA_KEYS, f"UnexpectedMetaDataKey {keys}"
    values = [c for c in next_cells() if c]
    assert len(values) == len(keys), "MetaDataLengthMismatch"
    meta = dict(zip(keys, values, strict=True))
    n_markers = int(meta["NumMarkers"])
    labels = [c for c in next_cells() if c]
    assert len(labels) == n_markers + 2, f"IncorrectNumColumnLabels: {len(labels)}"
    assert labels[:2] == ["Frame#", "Time"], "UnexpectedColumnLabel"
    xyz = [c for c in next_cells() if c]
    for i in range(n_markers):
        assert xyz[3 * i:3 * i + 3] == [f"X{i + 1}", f"Y{i + 1}", f"Z{i + 1}"], "UnexpectedColumnLabel"
    row = next_cells()
    while row and not row[0]:
        row = next_cells()
    times, pos = [], []
    expected = 2 + 3 * n_markers
    while row:
        assert len(row) == expected, f"RowLengthMismatch: frame {row[0]}: {len(row)} cells, expected {expected}"
        vals = np.full((n_markers, 3), np.nan)
        for j in range(n_markers):
            c = row[2 + 3 * j:5 + 3 * j]
            if all(c):
                vals[j] = [float(v) for v in c]
        times.append(float(row[1]))
        pos.append(vals)
        row = next_cells()
    return meta, labels[2:], np.asarray(times), np.asarray(pos)


def test_opensim_reads_a_trc_whose_last_marker_is_missing(tmp_path) -> None:
    info = TrialInfo(trial_id="t", subject_id="S1")
    ctx = StageContext(trial=info, out_dir=tmp_path)
    m, _ = walker_markers(4.0, rate_hz=30.0)
    pos = np.array(m.position_m)
    last = len(m.labels) - 1  # L_TOE in the model's order
    pos[:20, last] = np.nan  # the far toe before it comes into view
    pos[50, :] = np.nan  # a frame with no marker at all
    m = m.replace(position_m=pos)
    gait = GaitAnalysis().run(ctx, markers=m)["gait"]
    ReportFolder().run(ctx, gait=gait, markers=m)
    meta, names, t, got = read_trc_as_opensim((tmp_path / "t" / "trajectories.trc").read_text())
    assert names == list(m.labels) and int(meta["NumFrames"]) == len(t) == pos.shape[0]
    assert meta["Units"] == "mm" and float(meta["DataRate"]) == 30.0
    np.testing.assert_allclose(t, m.time_s, atol=1e-5)
    want = to_opensim_frame(pos, m.vertical_axis, m.progression_axis) * 1000.0
    assert np.isnan(got[:20, last]).all() and np.isnan(got[50]).all()
    np.testing.assert_allclose(got, want, atol=1e-3)  # NaN where the marker is missing, on both sides


def test_the_tokeniser_keeps_empty_cells_but_not_a_trailing_one() -> None:
    assert opensim_cells("1\t0.0\t\t\t") == ["1", "0.0", "", ""]
    assert opensim_cells("1\t0.0\t\t3") == ["1", "0.0", "", "3"]
