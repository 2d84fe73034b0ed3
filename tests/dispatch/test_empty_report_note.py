"""A trial reported without a complete stride is named in the run's notes, not only in its gait.json."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from kinegait.stages.analyze.gait_analysis import GaitAnalysis
from kinegait.stages.common.walker import walker_markers
from kinegait.stages.dispatch.report_folder import ReportFolder

from kinegait.artifacts import DispatchReceipt
from kinegait.cohort import resolve_trials
from kinegait.registry import registry
from kinegait.runner import RunOptions, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.stage import DispatchStage, StageContext
from kinegait.trial import TrialInfo


def _report(tmp_path: Path, trial_id: str, *, markers: bool = True) -> tuple[TrialInfo, DispatchReceipt]:
    info = TrialInfo(trial_id=trial_id, subject_id="S1")
    ctx = StageContext(trial=info, out_dir=tmp_path)
    m, _ = walker_markers(5.0, rate_hz=30.0)
    if not markers:  # a recording with no marker in view
        m = m.replace(position_m=np.full_like(m.position_m, np.nan))
    gait = GaitAnalysis().run(ctx, markers=m)["gait"]
    return info, ReportFolder().run(ctx, gait=gait, markers=m)["receipt"]  # type: ignore[return-value]


def test_cohort_notes_name_the_trial_without_markers(tmp_path: Path) -> None:
    """The walk-through: the paper pipeline on a recording without markers exited 0 with empty
    reports and nothing on the terminal."""
    notes = ReportFolder().finalize_cohort(tmp_path, [_report(tmp_path, "walk"), _report(tmp_path, "mug", markers=False)])
    assert len(notes) == 1 and notes[0].startswith("mug: no marker was identified in any frame"), notes
    rows = json.loads((tmp_path / "cohort_summary.json").read_text())["trials"]
    assert {r["trial"]: r["n_strides"] for r in rows}["mug"] == 0  # the cohort files are as before


class _Noting(DispatchStage):
    """Returns a note from its cohort step."""

    name = "kg-noting-local"
    version = "1"

    def run(self, ctx: StageContext, **inputs: Any) -> dict[str, Any]:
        return {"receipt": DispatchReceipt(destination="nowhere")}

    def finalize_cohort(self, out_dir: Path, receipts: list[tuple[TrialInfo, DispatchReceipt]],
                        failures: list[dict[str, str]] | None = None) -> list[str]:
        return [f"{len(receipts)} receipt(s) seen"]


def test_run_keeps_the_notes_of_a_dispatch_cohort_step(tmp_path: Path) -> None:
    (tmp_path / "t0.synth.yaml").write_text("n_frames: 6\nseed: 0\n")
    registry.register(_Noting)
    try:
        pipe = pipeline_from_dict({"kinegait": 1, "name": "p", "stages": {
            "src": {"use": "kg-synth"}, "det": {"use": "kg-bright"}, "ident": {"use": "kg-collect"},
            "an": {"use": "kg-summary"}, "out": {"use": _Noting.name, "inputs": {"gait": "an.gait"}}}})
        res = run_pipeline(pipe, resolve_trials([str(tmp_path / "t0.synth.yaml")]), RunOptions(out_dir=tmp_path / "o"))
    finally:
        registry.unregister(_Noting.name)
    assert not res.failures, res.failures
    assert "1 receipt(s) seen" in res.notes
    assert "1 receipt(s) seen" in json.loads((tmp_path / "o" / "run-report.json").read_text())["notes"]
