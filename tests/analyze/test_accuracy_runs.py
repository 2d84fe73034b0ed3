"""benchmarks/accuracy.py: event F1 on real trials within the spans where their truth is complete."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

from accuracy import complete_runs, run_counts
from kinegait.stages.common.gait_metrics import match_events


def _ev(*rows: tuple[str, str, float]) -> list[dict]:
    return [{"side": s, "kind": {"HS": "heel_strike", "TO": "toe_off"}[k], "time_s": t} for s, k, t in rows]


def test_runs_follow_the_gait_cycle_order() -> None:
    # R HS, L TO, L HS, R TO, R HS: complete; then a gap (the next L TO not recorded) and two plate events
    ev = _ev(("R", "HS", 0.64), ("L", "TO", 0.77), ("L", "HS", 1.14), ("R", "TO", 1.32), ("R", "HS", 1.73),
             ("L", "HS", 2.23), ("R", "TO", 2.40))
    assert complete_runs(ev) == [(0.64, 1.73)]
    assert complete_runs(ev, min_events=2) == [(0.64, 1.73), (2.23, 2.40)]
    # plate events of one foot only (HS and TO of the same foot) are never a run
    assert complete_runs(_ev(("R", "HS", 0.95), ("R", "TO", 1.53))) == []
    # events too far apart: something is missing even if the order fits
    assert complete_runs(_ev(("R", "HS", 0.0), ("L", "TO", 1.0), ("L", "HS", 1.4)), max_gap_s=0.8) == []


def test_detections_count_as_false_only_inside_runs() -> None:
    truth = _ev(("R", "HS", 0.64), ("L", "TO", 0.77), ("L", "HS", 1.14), ("R", "TO", 1.32))
    det = _ev(("R", "HS", 0.65), ("L", "TO", 0.80), ("L", "HS", 1.15),  # R TO at 1.32 missed
              ("R", "HS", 1.00),  # spurious, inside the run
              ("R", "HS", 1.75), ("L", "HS", 0.10))  # outside the run: truth unknown there
    pairs = match_events(det, truth)
    got = run_counts(pairs, det, complete_runs(truth))
    assert got == {"n_truth": 4, "n_matched": 3, "n_detected": 4}
