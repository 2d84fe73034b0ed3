"""kinegait demo: the fallback path (generated trajectories through pipelines/mocap.yaml)."""

from __future__ import annotations

import json

import typer
from kinegait.stages.commands.demo import register, run_demo, write_walker_cohort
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
