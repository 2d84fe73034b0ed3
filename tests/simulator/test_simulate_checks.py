"""`kinegait simulate`: impossible settings refused, an existing cohort not replaced unasked, and
the rendered body as tall as the truth says."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import typer
from kinegait.stages.commands import simulate as simulate_cmd
from kinegait.stages.source.simulated import (
    SimSpecError,
    SimulatedConfig,
    build_motion,
    cohort_outputs,
    simulate_cohort,
)
from kinegait.stages.source.simulator.gaitgen import Anthropometry, GaitParams, generate_gait, generate_static
from pydantic import ValidationError
from typer.testing import CliRunner


def _app() -> typer.Typer:
    app = typer.Typer()
    simulate_cmd.register(app)

    @app.command("noop")
    def _noop() -> None:  # a second command keeps typer's sub-command names
        pass

    return app


@pytest.mark.parametrize(("args", "option", "accepted"), [
    (["--n-strides", "1", "--subject-height", "175"], "--subject-height 175", "0.9-2.5 m"),
    (["--subject-height", "0.3"], "--subject-height 0.3", "0.9-2.5 m"),
    (["--drop-prob", "1.5"], "--drop-prob 1.5", "0-0.5"),
    (["--drop-prob", "-0.1"], "--drop-prob -0.1", "0-0.5"),
    (["--marker-diameter", "0"], "--marker-diameter 0", "0.003-0.1 m"),
    (["--camera-height", "-1"], "--camera-height -1", "0.05-2.5 m"),
    (["--distance", "0"], "--distance 0", "0.5-4.5 m"),
    (["--n-strides", "0"], "--n-strides 0", "1-50"),
    (["--static", "--duration", "0"], "--duration 0", "0.2-120 s"),
    (["--subject-height", "nan"], "--subject-height nan", "0.9-2.5 m"),
])
def test_trial_refuses_impossible_settings(tmp_path: Path, args: list[str], option: str, accepted: str) -> None:
    """QA: these exited 0 (All-NaN and sqrt warnings, or a trial of nothing)."""
    out = tmp_path / "x.zarr"
    r = CliRunner().invoke(_app(), ["simulate", "trial", str(out), *args])
    assert r.exit_code == 2, r.output
    assert option in r.output and accepted in r.output, r.output
    assert not out.exists()


def test_cohort_refuses_impossible_settings(tmp_path: Path) -> None:
    r = CliRunner().invoke(_app(), ["simulate", "cohort", str(tmp_path / "c"), "--marker-diameter", "0"])
    assert r.exit_code == 2 and "--marker-diameter 0" in r.output, r.output
    assert not (tmp_path / "c").exists()


def test_config_and_spec_constraints() -> None:
    """The same ranges hold where there is no CLI: a pipeline's source Config, a *.sim.yaml spec."""
    for bad in ({"drop_prob": 1.5}, {"marker_diameter_m": 0.0}, {"height_m": -1.0}, {"distance_m": 0.1},
                {"frame_rate_hz": 0.0}, {"block_frames": 0}):
        with pytest.raises(ValidationError):
            SimulatedConfig(**bad)
    SimulatedConfig(drop_prob=0.5, marker_diameter_m=0.003, height_m=2.5, distance_m=4.5)  # bounds accepted
    with pytest.raises(SimSpecError, match=r"height_m.*175.*0\.9-2\.5 m"):
        build_motion({"anthropometry": {"height_m": 175}}, 0, 0.0125)
    with pytest.raises(SimSpecError, match="n_strides"):
        build_motion({"n_strides": 0}, 0, 0.0125)
    with pytest.raises(SimSpecError, match="n_strides"):
        build_motion({"n_strides": 2.5}, 0, 0.0125)
    with pytest.raises(SimSpecError, match="duration_s"):
        build_motion({"pattern": "static", "duration_s": -1}, 0, 0.0125)


def test_cohort_refuses_existing_outputs_and_writes_nothing(tmp_path: Path) -> None:
    """QA: `simulate cohort` on a folder of processed stores replaced them and rewrote manifest.csv."""
    out = tmp_path / "c"
    kept = out / "S01_T01.zarr"
    kept.mkdir(parents=True)
    (kept / "marker").write_text("processed")
    (out / "manifest.csv").write_text("trial,subject\nS01_T01.zarr,S01\n")
    r = CliRunner().invoke(_app(), ["simulate", "cohort", str(out), "--subjects", "2", "--trials", "1"])
    assert r.exit_code == 2, r.output
    assert "already exist" in r.output and "--overwrite" in r.output
    assert "S01_T01.zarr" in r.output and "manifest.csv" in r.output
    assert (kept / "marker").read_text() == "processed"
    assert (out / "manifest.csv").read_text() == "trial,subject\nS01_T01.zarr,S01\n"
    assert sorted(p.name for p in out.iterdir()) == ["S01_T01.zarr", "manifest.csv"]  # nothing written
    # the library refuses the same way when asked not to overwrite, before writing anything
    with pytest.raises(FileExistsError, match=r"S01_T01\.zarr.*manifest\.csv"):
        simulate_cohort(out, subjects=2, trials=1, n_strides=1, overwrite=False)
    assert sorted(p.name for p in out.iterdir()) == ["S01_T01.zarr", "manifest.csv"]


def test_cohort_outputs_lists_what_simulate_cohort_writes() -> None:
    names = [str(p) for p in cohort_outputs(Path("c"), 2, 2, static=True)]
    assert names == ["c/static/S01_static.zarr", "c/static/S02_static.zarr", "c/S01_T01.zarr", "c/S01_T02.zarr",
                     "c/S02_T01.zarr", "c/S02_T02.zarr", "c/manifest.csv"]
    assert "c/static/S01_static.zarr" not in [str(p) for p in cohort_outputs(Path("c"), 1, 1, static=False)]


@pytest.mark.parametrize("height", [1.55, 1.75, 1.92])
def test_rendered_head_top_is_the_true_stature(height: float) -> None:
    """The truth's height_m is the top of the rendered head (Winter's vertex, 1.0 H). Until
    simulator 2 the head sphere topped out at 0.975 H, so a stature measured from the depth
    surface looked 4-5 cm low against the truth."""
    st = generate_static(Anthropometry(height_m=height), 1.0, 0, 0.0125)
    top = st.body.joints["head"][:, 2] + st.body.radii["head"]
    assert np.abs(top - height).max() < 0.003
    assert st.body.dims["height_m"] == pytest.approx(height)
    walk = generate_gait(GaitParams(n_strides=2), Anthropometry(height_m=height), 0, 0.0125)
    wtop = walk.body.joints["head"][:, 2] + walk.body.radii["head"]
    # walking: the trunk's lean and the pelvis' bob lower the head a little, never raise it above H
    assert wtop.max() < height + 0.01 and np.median(wtop) > height - 0.04


def test_overwrite_replaces_trial_stores_only(tmp_path: Path) -> None:
    """QA: `simulate trial OUT.zarr --overwrite` replaced OUT.zarr whatever it was: a folder of the
    user's named *.zarr was deleted without a word."""
    out = tmp_path / "mine.zarr"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    r = CliRunner().invoke(_app(), ["simulate", "trial", str(out), "--overwrite", "--n-strides", "1"])
    assert r.exit_code == 2, r.output
    assert "is not a trial store" in r.output
    assert (out / "notes.txt").read_text() == "keep me"


def test_motion_option_that_is_a_folder_says_so(tmp_path: Path) -> None:
    r = CliRunner().invoke(_app(), ["simulate", "trial", str(tmp_path / "o.zarr"), "--motion", str(tmp_path)])
    assert r.exit_code == 2, r.output
    assert f"--motion {tmp_path}: is a folder" in r.output


def test_trial_and_cohort_default_to_the_same_strides(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The user walk-through: `simulate trial` made 4 strides by default and `simulate cohort` 3."""
    from kinegait.stages.source import simulated

    asked: dict[str, object] = {}

    def fake_trial(out: Path, spec: dict, **kw: object) -> Path:
        asked["trial"] = spec["n_strides"]
        raise ValueError("stop here")  # the command reports it (exit 2) before opening a store

    def fake_cohort(out: Path, *a: object, n_strides: int | None = None, **kw: object) -> list:
        asked["cohort"] = n_strides
        return []

    monkeypatch.setattr(simulated, "simulate_trial", fake_trial)
    monkeypatch.setattr(simulated, "simulate_cohort", fake_cohort)
    r = CliRunner().invoke(_app(), ["simulate", "trial", str(tmp_path / "t.zarr")])
    assert r.exit_code == 2 and "stop here" in r.output, r.output
    r = CliRunner().invoke(_app(), ["simulate", "cohort", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    assert asked["trial"] == asked["cohort"] == simulate_cmd.N_STRIDES, asked
