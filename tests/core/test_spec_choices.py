"""A config field with a fixed set of choices (Literal): its choices are shown, and a near miss
gets a did-you-mean, in ``stages show`` and in spec errors."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from kinegait.cli import get_app
from kinegait.spec import SpecErrors, load_pipeline


def test_stages_show_lists_the_choices() -> None:
    res = CliRunner().invoke(get_app(), ["stages", "show", "report-folder"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "'png' | 'svg'" in res.output and "Literal" not in res.output


def test_a_near_miss_choice_gets_a_did_you_mean(tmp_path: Path) -> None:
    f = tmp_path / "spec.yaml"
    f.write_text("kinegait: 1\nname: t\nstages:\n  source: {use: mocap}\n  fill: {use: bezier}\n"
                 "  events: {use: events-gradient, inputs: {markers: fill.markers}}\n"
                 "  analyze: {use: spatiotemporal, inputs: {markers: fill.markers}}\n"
                 "  report: {use: report-folder, with: {c3d_frame: natve}, inputs: {markers: fill.markers}}\n")
    with pytest.raises(SpecErrors) as info:
        load_pipeline(f)
    (msg,) = [str(e) for e in info.value.errors]
    assert msg.startswith(f"{f}:8:50: stages.report.with.c3d_frame: Input should be 'walking-z-up' or 'native'")
    assert msg.endswith("(got 'natve'); did you mean 'native'?") and "Literal" not in msg


def test_a_choice_in_another_case_or_written_as_a_number_gets_its_hint(tmp_path: Path) -> None:
    """figure_format: PNG -> 'png' (difflib is case-sensitive: no hint before); a text choice
    written as a number (gait-analysis gradient_version: 2) -> quote it (the hint was "did you
    mean '2'?", which reads as the same value)."""
    f = tmp_path / "spec.yaml"
    f.write_text("kinegait: 1\nname: t\nstages:\n  source: {use: mocap}\n  fill: {use: bezier}\n"
                 "  analyze: {use: gait-analysis, with: {gradient_version: 2}, inputs: {markers: fill.markers}}\n"
                 "  report: {use: report-folder, with: {figure_format: PNG}, inputs: {markers: fill.markers}}\n")
    with pytest.raises(SpecErrors) as info:
        load_pipeline(f)
    hints = {e.path: e.hint for e in info.value.errors}
    assert hints["stages.report.with.figure_format"] == "did you mean 'png'?", hints
    assert hints["stages.analyze.with.gradient_version"].startswith("quote it: '2'"), hints
