"""Subject dimensions: names and aliases, YAML files, a static trial measured against truth, apply + plan."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import typer
from kinegait.stages.commands.subject import register
from kinegait.stages.common.subject_dims import (
    SubjectDimensions,
    SubjectFileError,
    body_travel_m,
    load_subject_file,
    measure_static,
    subject_yaml,
    to_floor,
)
from pydantic import ValidationError
from typer.testing import CliRunner

from kinegait.artifacts import Markers, Scene
from kinegait.store import TrialStore

PAPER = Path(__file__).resolve().parents[2] / "pipelines" / "paper.yaml"
HEIGHT_M = 1.62  # not the simulator's default 1.75: the measurement must not be a template


def _cli() -> typer.Typer:
    app = typer.Typer()
    register(app)

    @app.command("noop")
    def _noop() -> None:  # a second command keeps typer's sub-command names
        pass

    return app


# ------------------------------------------------------------------------------------------ names

def test_paper_symbols_are_aliases_of_the_canonical_names() -> None:
    d = SubjectDimensions(H0=1.7, H2=0.9, H4=0.5, W8=0.21, W=0.08, D1=0.2)
    assert d.height_m == 1.7 and d.hip_height_m == 0.9 and d.knee_height_m == 0.5
    assert d.heel_toe_m == 0.21 and d.depth_window_m == 0.08 and d.D1 == 0.2
    assert SubjectDimensions(hip_height_m=0.9) == SubjectDimensions(H2=0.9)
    # the dict identify reads: canonical keys, unmeasured left out
    assert d.to_subject_model() == {"height_m": 1.7, "hip_height_m": 0.9, "knee_height_m": 0.5,
                                    "heel_toe_m": 0.21, "D1": 0.2, "depth_window_m": 0.08}
    with pytest.raises(ValidationError):
        SubjectDimensions(hip_hieght_m=0.9)  # extra keys forbidden
    with pytest.raises(ValidationError, match="absurd"):
        SubjectDimensions(H0=1750.0)
    with pytest.raises(ValidationError, match="negative"):
        SubjectDimensions(D0=-0.1)
    with pytest.raises(ValidationError):
        d.height_m = 2.0  # frozen


def test_from_subject_model_ignores_foreign_keys() -> None:
    d = SubjectDimensions.from_subject_model({"height_m": 1.8, "thigh_m": 0.43, "note": "x"})
    assert d.to_subject_model() == {"height_m": 1.8}


# ------------------------------------------------------------------------------------------- YAML

def test_yaml_file_with_symbols_and_canonical_names(tmp_path) -> None:
    f = tmp_path / "s.yaml"
    f.write_text("subject_id: S07\nH0: 1.71\nhip_height_m: 0.88\nD0: 0.5\ntoe_height_m: ~\n")
    d = load_subject_file(f)
    assert d.to_subject_model() == {"height_m": 1.71, "hip_height_m": 0.88, "D0": 0.5}
    nested = tmp_path / "n.yaml"
    nested.write_text("subject_model:\n  H2: 0.9\n  W5: 0.18\n")
    assert load_subject_file(nested).to_subject_model() == {"hip_height_m": 0.9, "ankle_separation_m": 0.18}


def test_yaml_errors_name_file_line_key_and_suggest(tmp_path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("# measured by hand\nheight_m: 1.75\nhip_hieght_m: 0.9\nknee_height_m: -0.5\n"
                 "H0: 2.0\nD0: 450\nD1: thirty\n")
    with pytest.raises(SubjectFileError) as exc:
        load_subject_file(f)
    msg = str(exc.value)
    assert f"{f}:3: hip_hieght_m: unknown dimension; did you mean 'hip_height_m'?" in msg
    assert f"{f}:4: knee_height_m: -0.5 m is negative" in msg
    assert f"{f}:5: H0: height_m given twice (also line 2)" in msg
    assert f"{f}:6: D0: 450.0 m is absurd" in msg
    assert f"{f}:7: D1: expected a number of metres, got 'thirty'" in msg
    bad = tmp_path / "syntax.yaml"
    bad.write_text("height_m: 1.7\n  H2: [0.9\n")
    with pytest.raises(SubjectFileError, match=rf"{bad}:2: invalid YAML"):
        load_subject_file(bad)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1.7\n")
    with pytest.raises(SubjectFileError, match="must be a mapping"):
        load_subject_file(lst)


def test_yaml_refuses_dimensions_no_standing_adult_has(tmp_path) -> None:
    """Each value alone is a plausible length, but not together (a knee above the hip, inches
    for metres in the stature, a foot half a metre long)."""
    f = tmp_path / "odd.yaml"
    f.write_text("height_m: 0.69\nhip_height_m: 0.88\nknee_height_m: 0.95\nheel_height_m: 1.0\n"
                 "W5: 0.9\nW8: 0.55\n")
    with pytest.raises(SubjectFileError) as exc:
        load_subject_file(f)
    msg = str(exc.value)
    assert f"{f}:1: height_m: 0.69 m is not an adult's stature (0.9-2.5 m)" in msg
    assert f"{f}:2: hip_height_m: 0.88 m is not below height_m 0.69 m (line 1)" in msg
    assert f"{f}:3: knee_height_m: 0.95 m is not below hip_height_m 0.88 m (line 2)" in msg
    assert f"{f}:4: heel_height_m: 1.0 m is not below knee_height_m 0.95 m (line 3)" in msg
    assert f"{f}:5: ankle_separation_m: 0.9 m is wider than a standing person" in msg
    assert f"{f}:6: heel_toe_m: 0.55 m is not a heel-to-toe marker distance" in msg
    ok = tmp_path / "ok.yaml"
    ok.write_text("height_m: 1.75\nshoulder_height_m: 1.45\nhip_height_m: 0.92\nknee_height_m: 0.5\n"
                  "ankle_height_m: 0.08\nheel_height_m: 0.05\nW8: 0.2\n")
    assert load_subject_file(ok).knee_height_m == 0.5


def test_written_yaml_reads_back(tmp_path) -> None:
    d = SubjectDimensions(height_m=1.7012, D2=0.2, toe_separation_m=0.17)
    f = tmp_path / "s.yaml"
    f.write_text(subject_yaml(d, "a header\nover two lines", {"subject_id": "S01"}))
    text = f.read_text()
    assert "height_m: 1.7012  # H0: stature" in text and "subject_id: S01" in text
    assert "# hip_height_m:" in text and "(not measured)" in text  # unmeasured: commented out
    assert load_subject_file(f) == d


# ------------------------------------------------------------------------------ static trial

@pytest.fixture(scope="module")
def static_trial(tmp_path_factory):
    from kinegait.stages.source.simulated import simulate_trial

    root = tmp_path_factory.mktemp("static")
    path = root / "S01_static.zarr"
    simulate_trial(path, {"pattern": "static", "duration_s": 1.0, "seed": 2, "anthropometry": {"height_m": HEIGHT_M}},
                   subject_id="S01")
    st = TrialStore.open(path, mode="r+")
    truth_model = dict(st.root["truth"].attrs["subject_model"])
    assert truth_model["height_m"] == pytest.approx(HEIGHT_M)
    assert st.info.subject_model == {}  # measured blind: the simulator keeps the truth out of the facts
    dims, report = measure_static(path, PAPER)
    return path, dims, report, truth_model


def _truth_floor(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    st = TrialStore.open(path)
    roi = st.read_product("clean", "scene", Scene).params
    g = st.root["truth"]
    fc = to_floor(roi, np.asarray(g["marker_position_m"][...]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(fc, axis=0)
    return {lab: med[i] for i, lab in enumerate(g.attrs["labels"])}, roi


def test_measure_static_against_truth(static_trial) -> None:
    path, dims, report, _truth = static_trial
    truth, _roi = _truth_floor(path)
    assert report["frames"] >= 25 and report["identify_node"] == "identify"
    assert report["travel_m"] is not None and report["travel_m"] < 0.05  # standing: sway only
    for level, name in (("SHO", "shoulder_height_m"), ("FEM", "femur_height_m"), ("KNE", "knee_height_m"),
                        ("ANK", "ankle_height_m"), ("HEE", "heel_height_m")):
        got = getattr(dims, name)
        assert got is not None, name
        assert abs(got - truth[f"R_{level}"][2]) < 0.02, (name, got, truth[f"R_{level}"][2])
    # the hanging arm hides the greater trochanter in the simulated stance; when seen, it must fit
    if dims.hip_height_m is not None:
        assert abs(dims.hip_height_m - truth["R_HIP"][2]) < 0.02
    # stature against the truth's height_m, which is the rendered head top since simulator 2 (it
    # lay 2.5 % below and the measurement 6 cm low). The camera, below the head, cannot see the
    # crown: a few mm low, never high
    assert dims.height_m is not None and -0.012 < dims.height_m - _truth["height_m"] < 0.005, \
        (dims.height_m, _truth["height_m"])
    # sagittal distances
    sg = {k: v[[0, 2]] for k, v in truth.items()}
    assert dims.D2 is not None and abs(dims.D2 - np.linalg.norm(sg["R_FEM"] - sg["R_KNE"])) < 0.02
    assert dims.heel_toe_m is not None
    assert abs(dims.heel_toe_m - np.linalg.norm(sg["R_HEE"] - sg["R_TOE"])) < 0.02
    # a left-right separation is either credible or not reported
    for name in ("knee_separation_m", "ankle_separation_m", "heel_separation_m", "toe_separation_m"):
        v = getattr(dims, name)
        assert v is None or 0.08 <= v < 0.5


def test_body_travel_tells_standing_from_walking() -> None:
    rng = np.random.default_rng(0)
    sway = 0.01 * rng.standard_normal((60, 7))
    walk = np.linspace(-1.5, 1.5, 60)[:, None] + sway
    walk[:10] = np.nan  # not yet in view
    assert body_travel_m(sway) < 0.05 and 2.0 < body_travel_m(walk) < 2.5  # 5-95 % of the 2.5 m seen
    assert body_travel_m(np.full((5, 7), np.nan)) is None


def test_depth_motion_fraction_synthetic() -> None:
    """A body-sized block crossing the view moves; noise, flying pixels along edges and a few
    millimetres of sway do not."""
    from kinegait.stages.common.subject_dims import MAX_STATIC_MOTION_FRACTION, depth_motion_fraction

    rng = np.random.default_rng(0)
    t_n, h, w = 15, 120, 160
    base = np.full((t_n, h, w), 4000.0) + rng.normal(0, 5, (t_n, h, w))
    base[:, :, :8] = 0  # no depth measured there
    standing = base.copy()
    standing[:, 30:100, 70 - 1:90] = 2500.0 + rng.normal(0, 3, (t_n, 70, 21))  # sways by a pixel column
    standing[np.arange(t_n) % 2 == 0, 30:100, 69] = 4000.0
    edge = rng.random((t_n, 70)) < 0.5  # flying pixels: the silhouette's edge at a mixed depth
    standing[:, 30:100, 91][edge] = 3200.0
    walking = base.copy()
    for t in range(t_n):
        x0 = 10 + 9 * t
        walking[t, 30:100, x0:x0 + 20] = 2500.0
    assert depth_motion_fraction(standing.astype(np.uint16)) < 0.2 * MAX_STATIC_MOTION_FRACTION
    moving = depth_motion_fraction(walking.astype(np.uint16))
    assert moving > 3 * MAX_STATIC_MOTION_FRACTION
    assert moving == pytest.approx(18 * 68 / (h * (w - 8)), rel=0.15)  # the block's area less the eroded rim
    with pytest.raises(ValueError, match="3 frames"):
        depth_motion_fraction(walking[:2])


def test_measure_refuses_a_walking_trial(tmp_path, static_trial, monkeypatch) -> None:
    """Heights measured while walking are gait averages, not the standing dimensions identify
    expects: `subject measure` says so (exit 2, a wrong input) before running anything, so the
    trial's own products are not replaced by the static pipeline's (QA: the next `kinegait plan`
    showed 'config changed (lane_from_motion ...)'); --allow-walking measures a copy."""
    import kinegait.stages.common.subject_dims as sd
    from kinegait.stages.common.subject_dims import MAX_STATIC_MOTION_FRACTION, store_motion_fraction
    from kinegait.stages.source.simulated import simulate_trial

    walk = tmp_path / "walk.zarr"
    simulate_trial(walk, {"pattern": "healthy", "seed": 4, "n_strides": 2})
    assert store_motion_fraction(TrialStore.open(walk)) > 2 * MAX_STATIC_MOTION_FRACTION
    assert store_motion_fraction(TrialStore.open(static_trial[0])) < 0.2 * MAX_STATIC_MOTION_FRACTION
    out = tmp_path / "s.yaml"
    runner = CliRunner()
    res = runner.invoke(_cli(), ["subject", "measure", str(walk), "--out", str(out)])
    assert res.exit_code == 2 and "looks like a walking trial" in res.output, res.output
    assert "of the depth image moves" in res.output
    assert not out.exists()
    assert TrialStore.open(walk).nodes() == []  # nothing ran, nothing written
    res = runner.invoke(_cli(), ["subject", "measure", str(walk), "--out", str(out), "--allow-walking"])
    assert res.exit_code == 0 and out.exists(), res.output
    assert TrialStore.open(walk).nodes() == []  # measured on a copy
    # the second line: the body's travel after measuring, should the depth check let one through
    out.unlink()
    monkeypatch.setattr(sd, "MAX_STATIC_MOTION_FRACTION", 1.0)  # the CLI reads it at call time
    res = runner.invoke(_cli(), ["subject", "measure", str(walk), "--out", str(out)])
    assert res.exit_code == 2 and "moves" in res.output and "along the walkway" in res.output, res.output
    assert not out.exists()


def test_measure_apply_plan_cli(static_trial, tmp_path) -> None:
    path, _dims, _report, _truth = static_trial
    trial = tmp_path / "trial.zarr"
    shutil.copytree(path, trial)  # products included: the copy's image nodes are cached
    TrialStore.open(trial, mode="r+").update_info(subject_model={"thigh_m": 0.4, "hip_height_m": 0.9})
    spec = tmp_path / "static.yaml"
    spec.write_text(f"extends: {PAPER}\nname: paper-static\nstages:\n  fill: null\n  events: null\n"
                    "  analyze: null\n  report: null\n"
                    "  clean: {with: {static_reflectors: false, lane_from_motion: false}}\n"
                    "  identify: {with: {static_max_s: 1000000.0}}\n")
    from kinegait.cli import app as main_app

    runner = CliRunner()
    out = tmp_path / "subject.yaml"
    res = runner.invoke(_cli(), ["subject", "measure", str(trial), "--pipeline", str(spec), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "H4" in out.read_text() and "knee_height_m:" in out.read_text()
    res = runner.invoke(_cli(), ["subject", "measure", str(trial), "--out", str(out)])
    assert res.exit_code == 2 and "already exists" in res.output
    before = runner.invoke(main_app, ["plan", str(spec), str(trial), "--out", str(tmp_path / "o")])
    assert before.exit_code == 0 and "trial facts changed" not in before.output, before.output

    res = runner.invoke(_cli(), ["subject", "apply", str(out), str(trial)])
    assert res.exit_code == 0, res.output
    model = TrialStore.open(trial).info.subject_model
    measured = load_subject_file(out).to_subject_model()
    # the file's dimensions override; what it does not give (the hip, hidden in a static trial) stays
    assert "hip_height_m" not in measured
    assert model == {"thigh_m": 0.4, "hip_height_m": 0.9, **measured}
    after = runner.invoke(main_app, ["plan", str(spec), str(trial), "--out", str(tmp_path / "o")])
    assert after.exit_code == 0
    ident = [ln for ln in after.output.splitlines() if " identify " in ln]
    assert ident and "run" in ident[0] and "trial facts changed" in ident[0], after.output

    res = runner.invoke(_cli(), ["subject", "show", str(trial)])
    assert res.exit_code == 0 and "H4 knee_height_m" in res.output and "thigh_m" in res.output

    res = runner.invoke(_cli(), ["subject", "apply", str(out), str(trial), "--replace"])
    assert res.exit_code == 0 and TrialStore.open(trial).info.subject_model == measured


def test_apply_rejects_a_bad_file_before_touching_stores(static_trial, tmp_path) -> None:
    path, *_ = static_trial
    before = TrialStore.open(path).info.subject_model
    bad = tmp_path / "bad.yaml"
    bad.write_text("knee_hieght_m: 0.5\n")
    res = CliRunner().invoke(_cli(), ["subject", "apply", str(bad), str(path)])
    assert res.exit_code == 2 and "did you mean 'knee_height_m'" in res.output
    assert TrialStore.open(path).info.subject_model == before


def test_measured_markers_come_from_identify(static_trial) -> None:
    path, *_ = static_trial
    m = TrialStore.open(path).read_product("identify", "markers", Markers)
    assert m.frame == "camera" and np.isfinite(m.position_m[:, m.labels.index("R_KNE"), 0]).mean() > 0.9


def test_dimensions_from_markers_synthetic() -> None:
    """Exact geometry: heights, sagittal distances, separations; a heel/toe label swap and a
    distractor labelled as a marker do not spoil the result."""
    from kinegait.stages.common.subject_dims import dimensions_from_markers

    # floor frame: camera 0.9 m above the floor, walkway 2.75 m ahead; (s, w, h) -> camera (s, 0.9 - h, 2.75 + w)
    roi = {"centroid_m": [0.0, 0.9, 2.75], "walk_axis": [1.0, 0.0, 0.0], "lateral_axis": [0.0, 0.0, 1.0],
           "normal": [0.0, -1.0, 0.0], "offset_m": 0.9}
    levels = {"SHO": (0.0, 1.45), "HIP": (0.0, 0.92), "FEM": (0.01, 0.71), "KNE": (0.01, 0.50),
              "ANK": (0.0, 0.07), "HEE": (-0.07, 0.035), "TOE": (0.135, 0.024)}
    w_side = {"R": -0.15, "L": 0.02}
    labels = [f"{s}_{lv}" for s in "RL" for lv in levels]
    rng = np.random.default_rng(0)
    t_n = 20
    pos = np.full((t_n, len(labels), 3), np.nan)
    for i, lab in enumerate(labels):
        side, lv = lab.split("_")
        s, h = levels[lv]
        if lab == "R_HEE":
            s, h = levels["TOE"]  # identify swapped heel and toe
        elif lab == "R_TOE":
            s, h = levels["HEE"]
        if lab == "L_FEM":
            s, h = 1.4, 0.72  # a scene reflector
        if side == "L" and lv in ("SHO", "HIP"):
            continue  # hidden behind the trunk
        noise = rng.normal(0, 0.001, (t_n, 3))
        pos[:, i] = np.stack([s + noise[:, 0], 0.9 - h + noise[:, 1], 2.75 + w_side[side] + noise[:, 2]], axis=1)
    m = Markers(labels=labels, time_s=np.arange(t_n) / 30.0, position_m=pos,
                centroid_px=np.zeros((t_n, len(labels), 2), np.float32),
                confidence=np.ones((t_n, len(labels)), np.float32), filled=np.zeros((t_n, len(labels)), bool),
                valid=np.ones(t_n, bool))
    d = dimensions_from_markers(m, roi)
    for lv, name in (("SHO", "shoulder_height_m"), ("HIP", "hip_height_m"), ("FEM", "femur_height_m"),
                     ("KNE", "knee_height_m"), ("ANK", "ankle_height_m"), ("HEE", "heel_height_m"),
                     ("TOE", "toe_height_m")):
        assert d[name] == pytest.approx(levels[lv][1], abs=0.003), name
    assert d["D0"] == pytest.approx(0.53, abs=0.003) and d["D2"] == pytest.approx(0.21, abs=0.003)
    assert d["heel_toe_m"] == pytest.approx(np.hypot(0.205, 0.011), abs=0.003)
    for name in ("knee_separation_m", "ankle_separation_m", "heel_separation_m", "toe_separation_m"):
        assert d[name] == pytest.approx(0.17, abs=0.003), name


def test_subject_file_offsets_reach_the_frontal_model() -> None:
    """subject-model 1.8 read heel_offset_m as 'HEEL' (no such marker type): a measured offset was ignored."""
    from kinegait.stages.common.subject_dims import SubjectDimensions
    from kinegait.stages.identify.subject_model import SUBJECT_OFFSET_KEYS, SubjectModel, frontal_offsets

    cfg = SubjectModel.Config()
    got = frontal_offsets(cfg.frontal_offsets_m, {"heel_offset_m": 0.02, "height_m": 1.7, "shoulder_offset_m": 0.0,
                                                  "kne_offset_m": 0.01})
    assert got == {**cfg.frontal_offsets_m, "HEE": 0.02, "SHO": 0.0, "KNE": 0.01}
    assert frontal_offsets(cfg.frontal_offsets_m, {}) == cfg.frontal_offsets_m
    # every offset a subject file can give moves a marker type the labeller knows
    fields = {f for f in SubjectDimensions.model_fields if f.endswith("_offset_m")}
    assert fields == set(SUBJECT_OFFSET_KEYS)
    assert set(SUBJECT_OFFSET_KEYS.values()) <= {"SHO", "HIP", "FEM", "KNE", "ANK", "HEE", "TOE"}
