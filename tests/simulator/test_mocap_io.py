"""mocap_io: C3D / TRC / npz readers and marker maps."""

from __future__ import annotations

from pathlib import Path

import ezc3d
import numpy as np
import pytest
from kinegait.stages.common.mocap_io import (
    MODEL_MARKERS,
    MotionFileError,
    available_marker_maps,
    guess_axes,
    load_marker_map,
    load_motion,
    map_to_model,
    normalize_axis,
)

PIG = ["RASI", "RTHI", "RKNE", "RANK", "RHEE", "RTOE", "LASI", "LTHI", "LKNE", "LANK", "LHEE", "LTOE"]


def _walk(T: int, names: list[str], rate: float, vertical: int = 2, speed: float = 1.2) -> np.ndarray:
    """Deterministic markers in metres: walking along +X, ``vertical`` axis up, heights by name."""
    rng = np.random.default_rng(0)
    t = np.arange(T) / rate
    pos = np.zeros((T, len(names), 3))
    height = {"ASI": 0.95, "THI": 0.7, "KNE": 0.5, "ANK": 0.08, "HEE": 0.05, "TOE": 0.04}
    lat = 2 if vertical == 1 else 1
    for j, n in enumerate(names):
        pos[:, j, 0] = speed * t + 0.1 * np.sin(2 * np.pi * t) + rng.normal(0, 0.001)
        pos[:, j, vertical] = height.get(n[1:], 1.0)
        pos[:, j, lat] = 0.1 if n[0] == "R" else -0.1
    return pos


def write_c3d(path: Path, names: list[str], pos_m: np.ndarray, rate: float, events=(), gap=None) -> None:
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(names)
    pts = np.ones((4, len(names), pos_m.shape[0]))
    pts[:3] = np.transpose(pos_m * 1000.0, (2, 1, 0))
    if gap is not None:
        j, a, b = gap
        pts[:3, j, a:b] = 0.0  # C3D writers store unseen samples as zeros
    c["data"]["points"] = pts
    c.add_parameter("POINT", "UNITS", ["mm"])
    if events:
        c.add_parameter("EVENT", "USED", [len(events)])
        c.add_parameter("EVENT", "LABELS", [e[1] for e in events])
        c.add_parameter("EVENT", "CONTEXTS", [e[0] for e in events])
        c.add_parameter("EVENT", "TIMES", np.array([[0.0] * len(events), [e[2] for e in events]]))
    c.write(str(path))


def write_trc(path: Path, names: list[str], pos_m: np.ndarray, rate: float, units: str = "mm", blank=None) -> None:
    scale = 1000.0 if units == "mm" else 1.0
    T = pos_m.shape[0]
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate:.2f}\t{rate:.2f}\t{T}\t{len(names)}\t{units}\t{rate:.2f}\t1\t{T}",
        "Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t",
        "\t\t" + "\t".join(f"{a}{i + 1}" for i in range(len(names)) for a in "XYZ"),
        "",
    ]
    for f in range(T):
        cells = [f"{v * scale:.6f}" for v in pos_m[f].ravel()]
        if blank is not None and blank[0] == f:
            j = blank[1]
            cells[3 * j:3 * j + 3] = ["", "", ""]
        lines.append(f"{f + 1}\t{f / rate:.6f}\t" + "\t".join(cells))
    path.write_text("\n".join(lines) + "\n")


def test_c3d_roundtrip_events_gaps_and_axes(tmp_path: Path) -> None:
    names = PIG
    pos = _walk(120, names, 60.0)
    f = tmp_path / "walk.c3d"
    write_c3d(f, names, pos, 60.0, events=[("Right", "Foot Strike", 0.5), ("Left", "Foot Off", 0.7)], gap=(2, 10, 20))
    m = load_motion(f)
    assert m.names == names and m.rate_hz == 60.0
    assert m.positions_m.shape == (120, len(names), 3)
    ok = np.isfinite(m.positions_m)
    np.testing.assert_allclose(m.positions_m[ok], pos[ok], atol=1e-6)
    assert np.isnan(m.positions_m[10:20, 2]).all() and np.isfinite(m.positions_m[:10, 2]).all()
    assert m.vertical_axis == "+Z" and m.progression_axis == "+X"
    assert [(e["side"], e["kind"]) for e in m.events] == [("R", "heel_strike"), ("L", "toe_off")]
    assert m.events[0]["time_s"] == pytest.approx(0.5, abs=1e-6)
    mm = map_to_model(m)
    assert mm.names == list(MODEL_MARKERS) and mm.meta["marker_map"] == "plug-in-gait"
    knee = mm.positions_m[:, MODEL_MARKERS.index("R_KNE")]
    np.testing.assert_allclose(knee[:10], pos[:10, 2], atol=1e-6)
    assert np.isnan(knee[10:20]).all()
    assert np.isnan(mm.positions_m[:, MODEL_MARKERS.index("R_SHO")]).all()  # no shoulder in the file
    assert "ASIS" in mm.meta["marker_notes"]["R_HIP"]


def test_trc_mm_and_m_with_blank_cells(tmp_path: Path) -> None:
    names = ["R.ASIS", "R.Knee", "R.Ankle", "R.Heel", "R.MT5", "L.ASIS", "L.Knee", "L.Ankle", "L.Heel", "L.MT5"]
    pos = _walk(50, ["RASI", "RKNE", "RANK", "RHEE", "RTOE", "LASI", "LKNE", "LANK", "LHEE", "LTOE"], 100.0, vertical=1)
    for units in ("mm", "m"):
        f = tmp_path / f"walk_{units}.trc"
        write_trc(f, names, pos, 100.0, units=units, blank=(7, 1))
        m = load_motion(f)
        assert m.names == names and m.rate_hz == 100.0
        assert m.vertical_axis == "+Y" and m.progression_axis == "+X"
        ok = np.isfinite(m.positions_m)
        np.testing.assert_allclose(m.positions_m[ok], pos[ok], atol=2e-6)
        assert np.isnan(m.positions_m[7, 1]).all() and np.isfinite(m.positions_m[8, 1]).all()
    mm = map_to_model(m)
    assert mm.meta["marker_map"] == "opensim-rajagopal"
    np.testing.assert_allclose(mm.positions_m[:, MODEL_MARKERS.index("R_TOE")], pos[:, 4], atol=1e-6)


def test_trc_bad_lines_name_the_line(tmp_path: Path) -> None:
    f = tmp_path / "bad.trc"
    write_trc(f, ["A", "B"], np.zeros((3, 2, 3)), 60.0)
    text = f.read_text().splitlines()
    text[7] = text[7].replace("0.000000", "zz", 1)
    f.write_text("\n".join(text))
    with pytest.raises(MotionFileError, match=r"bad\.trc: line 8"):
        load_motion(f)
    g = tmp_path / "x.trc"
    g.write_text("hello\n")
    with pytest.raises(MotionFileError, match="PathFileType"):
        load_motion(g)
    h = tmp_path / "a.txt"
    h.write_text("")
    with pytest.raises(MotionFileError, match="unknown motion format"):
        load_motion(h)


def test_cluster_mean_and_explicit_map(tmp_path: Path) -> None:
    names = ["R_THIGH_1", "R_THIGH_2", "R_THIGH_3", "R_THIGH_4", "R_HEEL", "R_MT_5", "R_ASIS"]
    pos = np.random.default_rng(1).normal(size=(5, len(names), 3))
    pos[2, 1] = np.nan
    f = tmp_path / "hyb.trc"
    write_trc(f, names, pos, 100.0, units="m")
    mm = map_to_model(load_motion(f), "qualisys_hybrid")
    fem = mm.positions_m[:, MODEL_MARKERS.index("R_FEM")]
    np.testing.assert_allclose(fem[[0, 1, 3, 4]], pos[[0, 1, 3, 4], :4].mean(axis=1), atol=1e-6)
    assert np.isnan(fem[2]).all()  # a member missing -> the cluster centre is missing
    assert mm.meta["marker_sources"]["R_FEM"] == names[:4]


def test_marker_maps_are_valid() -> None:
    maps = available_marker_maps()
    assert len(maps) >= 7
    for name in maps:
        mm = load_marker_map(name)
        assert set(mm.markers) <= set(MODEL_MARKERS)


def test_bad_marker_map(tmp_path: Path) -> None:
    f = tmp_path / "m.yaml"
    f.write_text("markers:\n  R_FOO: [X]\n")
    with pytest.raises(MotionFileError, match="R_FOO"):
        load_marker_map(f)


def test_axis_helpers() -> None:
    assert normalize_axis("X-") == "-X" and normalize_axis("z") == "+Z"
    pos = _walk(60, PIG, 60.0, vertical=1)
    pos[..., 0] *= -1
    assert guess_axes(pos) == ("+Y", "-X")


@pytest.mark.shared
def test_realgait_npz_and_raw_agree(realgait_dir: Path) -> None:
    npz = load_motion(realgait_dir / "c3dorg" / "s09_PlugInC3D.npz")
    raw = load_motion(realgait_dir / "c3dorg" / "raw" / "PlugInC3D.c3d")
    a, b = map_to_model(npz), map_to_model(raw)
    assert a.meta["marker_map"] == b.meta["marker_map"] == "plug-in-gait"
    np.testing.assert_allclose(a.positions_m, b.positions_m, equal_nan=True, atol=1e-9)
    assert [e["kind"] for e in a.events] == [e["kind"] for e in b.events]
    np.testing.assert_allclose([e["time_s"] for e in a.events], [e["time_s"] for e in b.events], atol=1e-6)
    assert a.knee_ref is not None and a.knee_ref[1].shape[1] == 2


@pytest.mark.shared
def test_realgait_every_trial_maps(realgait_dir: Path) -> None:
    expected = {"opencap": "opencap", "s26_Capture": "qualisys-s26", "s26_Walking": "qualisys-hybrid",
                "s00": "codamotion", "BTS": "bts", "gait2354": "opensim-gait2354", "rajagopal": "opensim-rajagopal",
                "s09": "plug-in-gait", "s10": "plug-in-gait"}
    for f in sorted(realgait_dir.glob("*/*.npz")):
        m = load_motion(f)
        if "OptiTrack" in f.name:
            with pytest.raises(MotionFileError, match="no shipped marker map"):
                map_to_model(m)
            continue
        mm = map_to_model(m)
        for key, name in expected.items():
            if key in str(f):
                assert mm.meta["marker_map"] == name, f
        n_mapped = len(mm.meta["marker_sources"])
        assert n_mapped >= 8, (f, n_mapped)


def test_trc_header_values_padded_with_empty_cells(tmp_path: Path) -> None:
    """QA: OpenSim's own example motion_capture_walk.trc writes its header values with double tabs
    ('100.0<TAB><TAB>100.0 ...'); it was refused as '12 values for 8 header keys'."""
    names = ["A", "B"]
    pos = _walk(20, names, 100.0)
    f = tmp_path / "padded.trc"
    write_trc(f, names, pos, 100.0)
    text = f.read_text().splitlines()
    text[2] = "\t\t".join(c for c in text[2].split("\t") if c) + "\t"
    f.write_text("\n".join(text) + "\n")
    m = load_motion(f)
    assert m.names == names and m.rate_hz == 100.0 and m.positions_m.shape == (20, 2, 3)
    np.testing.assert_allclose(m.positions_m, pos, atol=2e-6)


def test_trc_truncated_file_is_refused(tmp_path: Path) -> None:
    """QA: a TRC cut to half its size was read as a trial of half the frames, without a word."""
    names = ["A", "B"]
    pos = _walk(40, names, 100.0)
    f = tmp_path / "cut.trc"
    write_trc(f, names, pos, 100.0)
    full = f.read_text()
    f.write_text(full[: len(full) // 2])
    with pytest.raises(MotionFileError, match=r"cut\.trc: line \d+: the file ends after \d+ data rows .*NumFrames = 40"):
        load_motion(f)
    # a writer that leaves a dropped frame's row out still fits NumFrames on the Time grid
    lines = full.splitlines()
    del lines[6 + 10]
    f.write_text("\n".join(lines) + "\n")
    m = load_motion(f)
    assert m.positions_m.shape[0] == 40 and np.isnan(m.positions_m[10]).all()


def test_c3d_truncated_file_is_refused(tmp_path: Path) -> None:
    """QA: a C3D cut to half its size was read as a trial of the frames before the cut (ezc3d says
    nothing and shortens its header copy); the raw header's frame count tells."""
    names = PIG
    f = tmp_path / "walk.c3d"
    write_c3d(f, names, _walk(400, names, 100.0), 100.0)
    assert load_motion(f).positions_m.shape[0] == 400
    data = f.read_bytes()
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(MotionFileError, match=r"cut\.c3d: the file holds \d+ of the 400 frames"):
        load_motion(cut)


def test_motion_path_that_is_a_folder_says_so(tmp_path: Path) -> None:
    """QA: a folder given as the motion file was reported as 'no such motion file'."""
    folder = tmp_path / "walk.c3d"
    folder.mkdir()
    with pytest.raises(MotionFileError, match=r"walk\.c3d: is a folder, expected a motion file"):
        load_motion(folder)
    with pytest.raises(MotionFileError, match="no such motion file"):
        load_motion(tmp_path / "absent.trc")
