"""The ``simulated`` source plugin, store layout, and the simulate / inspect commands."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import typer
from kinegait.stages.commands import inspect as inspect_cmd
from kinegait.stages.commands import simulate as simulate_cmd
from kinegait.stages.common.mocap_io import MODEL_MARKERS
from kinegait.stages.source.simulated import SimSpecError, SimulatedSource, read_sim_spec, simulate_cohort
from typer.testing import CliRunner

from kinegait.stage import StageContext
from kinegait.store import TrialStore
from kinegait.testing import StageContractTests
from kinegait.trial import TrialInfo


class TestSimulatedContract(StageContractTests):
    stage_class = SimulatedSource


def _materialize(tmp_path: Path, src: Path, **cfg) -> TrialStore:
    stage = SimulatedSource({"drop_prob": 0.05, **cfg})
    info = TrialInfo(trial_id=stage.trial_id(str(src)))
    with TrialStore.create(tmp_path / "t.zarr", info) as store:
        stage.materialize(StageContext(trial=info), str(src), store)
    return TrialStore.open(tmp_path / "t.zarr")


@pytest.fixture(scope="module")
def sim_store(tmp_path_factory) -> TrialStore:
    d = tmp_path_factory.mktemp("sim")
    spec = d / "walk.sim.yaml"
    spec.write_text("pattern: hemiparetic\nseed: 4\nsubject: S07\nn_strides: 1\nanthropometry: {height_m: 1.68}\n")
    return _materialize(d, spec)


def test_accepts_and_trial_id() -> None:
    assert SimulatedSource.accepts("a/b/walk1.sim.yaml")
    assert SimulatedSource.accepts("x.c3d") and SimulatedSource.accepts("x.TRC") and SimulatedSource.accepts("x.npz")
    assert not SimulatedSource.accepts("x.zarr") and not SimulatedSource.accepts("x.yaml")
    assert SimulatedSource().trial_id("a/walk1.sim.yaml") == "walk1"


def test_store_layout(sim_store: TrialStore) -> None:
    st = sim_store
    n = st.n_frames
    fr = st.read_frames(range(0, n), lazy=False)
    assert fr.ir.shape == (n, 424, 512) and fr.depth.dtype == np.uint16
    assert (np.diff(fr.timestamp_us) > 0).all()
    g = st.root["truth"]
    assert g["marker_position_m"].shape == (n, 14, 3) and g["marker_position_m"].dtype == np.float64
    assert g["marker_px"].shape == (n, 14, 2) and g["marker_px"].dtype == np.float32
    assert g["visibility"].dtype == np.int8 and set(np.unique(g["visibility"][...])) <= {0, 1, 2, 3}
    assert g["knee_angle_deg"].shape == (n, 2)
    assert g["distractor_px"].shape[1] == 2 and g["distractor_position_m"].shape[0] >= 3
    a = dict(g.attrs)
    assert a["labels"] == list(MODEL_MARKERS) and a["walking_direction"] == "+X"
    assert a["marker_diameter_m"] == 0.025 and a["motion_source"].startswith("generated:hemiparetic")
    assert {e["kind"] for e in a["events"]} == {"heel_strike", "toe_off"}
    assert a["strides"] and {"stance_pct", "length_m", "duration_s"} <= set(a["strides"][0])
    assert a["steps"] and a["subject_model"]["height_m"] == pytest.approx(1.68)
    # times in seconds from the first frame's timestamp
    t_end = (fr.timestamp_us[-1] - fr.timestamp_us[0]) / 1e6
    assert all(0 <= e["time_s"] <= t_end + 1e-9 for e in a["events"])
    np.testing.assert_allclose(g["time_s"][...], (fr.timestamp_us - fr.timestamp_us[0]) / 1e6)
    info = st.info
    assert info.subject_id == "S07" and info.frame_rate_hz == 30.0
    assert len(info.scene.floor_corners_camera_m) == 4
    corners = np.array(info.scene.floor_corners_camera_m)
    assert np.allclose(corners[:, 1], 0.9) and np.allclose(corners[:, 2].mean(), 2.75)  # floor below a 0.9 m camera
    assert info.intrinsics.fx == pytest.approx(365.456)
    assert info.subject_model == {}  # the true body stays in truth/: identify must estimate it


def test_dropped_frames_recorded(sim_store: TrialStore) -> None:
    ts = sim_store.read_frames().timestamp_us
    gaps = np.round(np.diff(ts) / 33333.3).astype(int)
    assert gaps.min() == 1
    assert (gaps >= 2).sum() == sim_store.root["truth"].attrs["n_dropped_frames"]


def test_bad_trial_descriptions(tmp_path: Path) -> None:
    f = tmp_path / "x.sim.yaml"
    f.write_text("pattern: moonwalk\n")
    with pytest.raises(SimSpecError, match=r"x\.sim\.yaml: pattern"):
        read_sim_spec(f)
    f.write_text("patern: healthy\n")
    with pytest.raises(SimSpecError, match="unknown key"):
        read_sim_spec(f)
    f.write_text("- a\n- b\n")
    with pytest.raises(SimSpecError, match="expected a mapping"):
        read_sim_spec(f)
    f.write_text("pattern: healthy\nanthropometry: {heigth_m: 2}\n")
    with pytest.raises(SimSpecError, match="anthropometry"):
        _materialize(tmp_path, f)
    assert not (tmp_path / "t.zarr").exists()  # nothing half-written


def test_motion_file_source(tmp_path: Path) -> None:
    """A TRC written here (generated markers, renamed to Plug-in-Gait names) renders through the source."""
    from kinegait.stages.source.simulator.gaitgen import GaitParams, generate_gait

    g = generate_gait(GaitParams(n_strides=1), seed=0)
    pig = {"HIP": "ASI", "FEM": "THI", "KNE": "KNE", "ANK": "ANK", "HEE": "HEE", "TOE": "TOE", "SHO": "SHO"}
    names = [n[0] + pig[n[2:]] for n in MODEL_MARKERS]
    p = g.motion.positions_m[::5]  # 100 Hz, gait-lab frame (X forward, Y left, Z up)
    pos = np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)  # OpenSim TRC: Y up, Z to the right
    lines = ["PathFileType\t4\t(X/Y/Z)\tx.trc", "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits",
             f"100\t100\t{len(pos)}\t{len(names)}\tm", "Frame#\tTime\t" + "\t\t\t".join(names),
             "\t\t" + "\t".join(f"{a}{i + 1}" for i in range(len(names)) for a in "XYZ"), ""]
    for f, row in enumerate(pos):
        lines.append(f"{f + 1}\t{f / 100:.4f}\t" + "\t".join(f"{v:.6f}" for v in row.ravel()))
    trc = tmp_path / "walk.trc"
    trc.write_text("\n".join(lines) + "\n")
    st = _materialize(tmp_path, trc, drop_prob=0.0)
    g2 = st.root["truth"]
    assert g2.attrs["motion_source"].startswith("trc:")
    assert st.n_frames == pytest.approx(len(pos) / 100 * 30, abs=2)
    assert (g2["visibility"][:, MODEL_MARKERS.index("R_KNE")] == 0).mean() > 0.8


def _app() -> typer.Typer:
    app = typer.Typer()
    simulate_cmd.register(app)
    inspect_cmd.register(app)
    return app


def test_cli_trial_static_and_inspect(tmp_path: Path) -> None:
    runner = CliRunner()
    app = _app()
    out = tmp_path / "static.zarr"
    r = runner.invoke(app, ["simulate", "trial", str(out), "--static", "--seed", "3", "--duration", "1.5"])
    assert r.exit_code == 0, r.output
    st = TrialStore.open(out)
    assert st.root["truth"].attrs["events"] == [] and st.n_frames > 35
    png = tmp_path / "f.png"
    r = runner.invoke(app, ["inspect", str(out), "--frame", "10", "--png", str(png)])
    assert r.exit_code == 0, r.output
    import cv2

    img = cv2.imread(str(png))
    assert img.shape[1] == 2 * img.shape[0] * 512 // 424 or img.shape[1] > img.shape[0]
    # truth circles are drawn in green (visible markers)
    assert ((img[..., 1] == 255) & (img[..., 0] == 0) & (img[..., 2] == 0)).sum() > 50
    r = runner.invoke(app, ["inspect", str(out), "--frame", "100000", "--png", str(png)])
    assert r.exit_code == 2 and "out of range" in r.output
    r = runner.invoke(app, ["simulate", "trial", str(out)])
    assert r.exit_code == 2 and "already exists" in r.output
    r = runner.invoke(app, ["simulate", "trial", str(tmp_path / "x.zarr"), "--pattern", "moonwalk"])
    assert r.exit_code == 2


@pytest.mark.slow
def test_cohort_manifest(tmp_path: Path) -> None:
    made = simulate_cohort(tmp_path / "c", subjects=2, trials=1, n_strides=1, seed=1)
    assert len(made) == 2
    text = (tmp_path / "c" / "manifest.csv").read_text().splitlines()
    assert text[0] == "trial,subject,condition,visit"
    assert text[1] == "S01_T01.zarr,S01,healthy,1" and text[2] == "S02_T01.zarr,S02,hemiparetic,1"
    assert TrialStore.is_store(tmp_path / "c" / "static" / "S01_static.zarr")
    from kinegait.cohort import read_manifest

    rows = read_manifest(tmp_path / "c" / "manifest.csv")
    assert all(TrialStore.is_store(r.src) for r in rows)
