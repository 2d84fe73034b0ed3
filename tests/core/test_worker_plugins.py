"""A plugin known where the run started but not in a worker process is named as such."""

from __future__ import annotations

from pathlib import Path

from kinegait.artifacts import Markers
from kinegait.cohort import resolve_trials
from kinegait.registry import registry
from kinegait.runner import RunOptions, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.stage import FillStage, StageContext


class KeepAll(FillStage):
    """Leaves the markers as they are."""

    name = "kg-keep-all-local"
    version = "1"

    def fill(self, ctx: StageContext, markers: Markers) -> Markers:
        return markers


def test_plugin_missing_in_the_worker_says_so(tmp_path: Path) -> None:
    """The walk-through: a cluster worker without the plugin's package failed the node with only
    "PluginError: unknown plugin 'hold-last'", a name the spec had just been validated with."""
    (tmp_path / "t0.synth.yaml").write_text("n_frames: 6\nseed: 0\n")
    registry.register(KeepAll)
    try:
        pipe = pipeline_from_dict({"kinegait": 1, "name": "p", "stages": {
            "src": {"use": "kg-synth"}, "det": {"use": "kg-bright"}, "ident": {"use": "kg-collect"},
            "fill": {"use": KeepAll.name}}})
    finally:
        registry.unregister(KeepAll.name)  # as on a worker that lacks the package
    res = run_pipeline(pipe, resolve_trials([str(tmp_path / "t0.synth.yaml")]), RunOptions(out_dir=tmp_path / "out"))
    (fail,) = res.failures
    assert fail["node"] == "fill", res.failures
    assert f"unknown plugin '{KeepAll.name}' in the worker process on " in fail["error"], fail
    assert "not installed in this worker's environment" in fail["error"], fail
