"""kinegait demo: the fallback path (generated trajectories through pipelines/mocap.yaml)."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from kinegait.stages.commands.demo import DEMO_MARKER, is_demo_folder, register, run_demo, write_walker_cohort
from kinegait.stages.common.mocap_io import load_motion, map_to_model
from typer.testing import CliRunner


def test_generated_cohort_is_readable_by_mocap_io(tmp_path) -> None:
    (p,) = write_walker_cohort(tmp_path, 1, 1, 3.0, seed=1)
    m = map_to_model(load_motion(p))
    assert m.meta["marker_map"] == "kinegait-model"
    assert m.vertical_axis == "+Z" and len(m.events) >= 4 and m.knee_ref is not None


def test_demo_fallback_runs_and_reports(tmp_path) -> None:
    lines: list[str] = []
    rc = run_demo(tmp_path / "out", subjects=1, trials=2, duration_s=3.0, force_mocap=True, echo=lines.append)
    assert rc == 0
    text = "\n".join(lines)
    assert "NOTE: running pipelines/mocap.yaml" in text and "S01_T02" in text
    assert "not a patient model" in text  # its knee peaks are not clinical values
    assert "hemiparetic-like" not in text  # one subject: S01 walks symmetrically (it named "S02, S04")
    rep = json.loads((tmp_path / "out" / "S01_T01" / "gait.json").read_text())
    assert len(rep["steps"]) >= 3
    assert (tmp_path / "out" / "cohort.html").is_file()


def test_demo_command_refuses_foreign_folder(tmp_path) -> None:
    app = typer.Typer()
    register(app)

    @app.command("noop")
    def _noop() -> None:  # a second command so typer keeps sub-command names
        pass

    (tmp_path / "keep.txt").write_text("user data")
    res = CliRunner().invoke(app, ["demo", "--out", str(tmp_path)])
    assert res.exit_code == 2 and (tmp_path / "keep.txt").exists()


def _demo_app(monkeypatch, calls: list[Path]) -> typer.Typer:
    """The demo command with run_demo replaced by a recorder (the guard runs, the demo does not)."""
    import kinegait.stages.commands.demo as demo_mod

    monkeypatch.setattr(demo_mod, "run_demo", lambda out, *a, **k: calls.append(out) or 0)
    app = typer.Typer()
    register(app)

    @app.command("noop")
    def _noop() -> None:
        pass

    return app


def test_demo_refuses_a_run_output_folder(tmp_path, monkeypatch) -> None:
    # a `kinegait run --out` folder: run-report.json, reports and an imported trial store beside them
    out = tmp_path / "results"
    (out / "walk.zarr").mkdir(parents=True)
    (out / "walk.zarr" / "zarr.json").write_text("{}")
    (out / "run-report.json").write_text(json.dumps({"trials": [{"trial": "walk", "store": str(out / "walk.zarr")}]}))
    calls: list[Path] = []
    res = CliRunner().invoke(_demo_app(monkeypatch, calls), ["demo", "--out", str(out)])
    assert res.exit_code == 2 and "not written by kinegait demo" in res.output
    assert (out / "walk.zarr" / "zarr.json").is_file() and not calls


def test_demo_replaces_its_own_folder(tmp_path, monkeypatch) -> None:
    marked = tmp_path / "marked"
    marked.mkdir()
    (marked / DEMO_MARKER).write_text("")
    (marked / "old.txt").write_text("previous demo")
    calls: list[Path] = []
    app = _demo_app(monkeypatch, calls)
    res = CliRunner().invoke(app, ["demo", "--out", str(marked)])
    assert res.exit_code == 0, res.output
    assert not marked.exists()  # replaced (run_demo, stubbed here, writes it again)
    assert calls == [marked]
    # a project whose stores sit in sim/ beside a run-report.json and the user's notes (the review:
    # the pre-marker guess took it for an old demo folder and deleted it), relative or absolute
    proj = tmp_path / "proj"
    (proj / "sim" / "walk.zarr").mkdir(parents=True)
    (proj / "notes").mkdir()
    (proj / "notes" / "thesis.txt").write_text("mine")
    for store in ("proj/sim/walk.zarr", str(proj / "sim" / "walk.zarr")):
        (proj / "run-report.json").write_text(json.dumps({"trials": [{"store": store}]}))
        res = CliRunner().invoke(app, ["demo", "--out", str(proj)])
        assert res.exit_code == 2 and "not written by kinegait demo" in res.output
        assert (proj / "notes" / "thesis.txt").read_text() == "mine" and calls == [marked]


def test_run_demo_marks_its_folder(tmp_path) -> None:
    rc = run_demo(tmp_path / "out", subjects=1, trials=1, duration_s=3.0, force_mocap=True, echo=lambda *_: None)
    assert rc == 0 and is_demo_folder(tmp_path / "out")
