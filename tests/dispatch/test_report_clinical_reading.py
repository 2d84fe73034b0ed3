"""report-folder 7 / spatiotemporal 4: what a clinician reads on report.html and cohort.html.

From a physiotherapist's walk-through of the demo's reports: the knee figure's SD band was not
gait.json's SD, the table did not say which side a step is or which way the symmetry index points,
the data-quality list spoke of "the valid scene region", "clean stage" and a gap "4.00-4.27 s
(longer than max_gap_s=0.3 s)", and cohort.html mixed patients, put visit 10 before visit 2 and
showed cadence as 109.511 under the heading cadence_steps_per_min.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from kinegait.stages.analyze.gait_analysis import GaitAnalysis
from kinegait.stages.common.walker import walker_markers
from kinegait.stages.dispatch.report_folder import ReportFolder, knee_cycle_figure, render_html
from kinegait.stages.fill.bezier import BezierFill

from kinegait.stage import StageContext
from kinegait.trial import TrialInfo


def _band_top(rf, ax_index: int, pct: np.ndarray) -> np.ndarray | None:
    """Upper edge of the side's coloured ±1 SD band drawn on panel ``ax_index`` (None: no band)."""
    from matplotlib.collections import PolyCollection

    ax = rf.axes[ax_index]
    bands = [a for a in rf._dynamic if isinstance(a, PolyCollection) and a.axes is ax]
    if not bands:
        return None
    v = bands[0].get_paths()[0].vertices
    return np.array([v[np.isclose(v[:, 0], x), 1].max() for x in pct])


def test_knee_band_is_the_sample_sd_of_the_strides() -> None:
    """Two strides 4 deg apart: SD (ddof 1) 2.83 deg, as gait.json computes it; the figure drew 2.0
    (the population SD). One stride: no band, as gait.json's SD is null."""
    pct = np.linspace(0, 100, 101)
    base = 30.0 + 25.0 * np.sin(np.pi * pct / 100.0)
    cycles = np.full((2, 3, 101), np.nan)
    cycles[0, 0], cycles[0, 1] = base, base + 4.0
    cycles[1, 0] = base
    report = {"summary": {"per_side": {"stance_pct": {"L": {"mean": 60.0}, "R": {"mean": 61.0}}}}}
    rf = knee_cycle_figure(report, cycles)
    top = _band_top(rf, 0, pct)
    assert top is not None
    np.testing.assert_allclose(top - (base + 2.0), np.sqrt(8.0), atol=1e-6)
    assert _band_top(rf, 1, pct) is None


def test_knee_band_matches_gait_json(tmp_path) -> None:
    """On an analysed walk, the band's half width is gait.json's knee_cycle SD (3 decimals there)."""
    ctx = StageContext(trial=TrialInfo(trial_id="t", subject_id="S1"), out_dir=tmp_path)
    m, _ = walker_markers(8.0, rate_hz=30.0, noise_m=0.004, seed=5)
    gait = GaitAnalysis().run(ctx, markers=m)["gait"]
    rep = gait.report
    rf = knee_cycle_figure(rep, np.asarray(gait.cycle_knee_deg))
    pct = np.linspace(0, 100, 101)
    for k, side in enumerate("LR"):
        cyc = rep["knee_cycle"][side]
        assert cyc["n"] >= 2
        mean = np.array(cyc["mean"], float)
        sd = np.array(cyc["sd"], float)
        assert np.nanmax(sd) > 0.05  # a band whose width can tell ddof 1 from ddof 0
        top = _band_top(rf, k, pct)
        assert top is not None
        np.testing.assert_allclose(top - mean, sd, atol=2e-3)


def _page(tmp_path, **cfg) -> str:
    ctx = StageContext(trial=TrialInfo(trial_id="t", subject_id="S1"), out_dir=tmp_path)
    m, _ = walker_markers(6.0, rate_hz=30.0)
    gait = GaitAnalysis(cfg).run(ctx, markers=m)["gait"]
    return render_html(gait.report, np.asarray(gait.cycle_knee_deg), m)


def test_the_table_says_how_to_read_it(tmp_path) -> None:
    page = _page(tmp_path)
    assert "A step is named by its leading foot" in page
    assert "positive when the right value is the larger" in page and "neither side is the reference" in page
    assert "each where its foot stood flat" in page  # the default length_method, flat-foot
    assert "HEE heel" in page and "KNE lateral femoral epicondyle" in page  # the markers are named
    text = re.sub(r"data:image/png;base64,[^\"]+", "", page)  # the words, not the figures' bytes
    assert "clean stage" not in text and "NaN" not in text
    other = _page(tmp_path, length_method="heel-strike")
    assert "at the leading heel's strike" in other and "each where its foot stood flat" not in other


def test_unfilled_gap_note_gives_the_time_the_fill_limits(tmp_path) -> None:
    """A gap of 9 missing frames at 30 Hz: 3.00-3.27 s first to last missing sample, 0.33 s between the
    samples around it, which is what max_gap_s (0.3 s) limits; the note said only '3.00-3.27 s (longer
    than max_gap_s=0.3 s)'."""
    ctx = StageContext(trial=TrialInfo(trial_id="t", subject_id="S1"), out_dir=tmp_path)
    m, _ = walker_markers(6.0, rate_hz=30.0)
    pos = np.array(m.position_m)
    j = m.labels.index("L_FEM")
    pos[90:99, j] = np.nan
    filled = BezierFill().run(ctx, markers=m.replace(position_m=pos))["markers"]
    notes = GaitAnalysis().run(ctx, markers=filled)["gait"].report["quality"]["notes"]
    gap = [n for n in notes if n.startswith("L_FEM")]
    assert gap == ["L_FEM not seen from 3.00 to 3.27 s and not filled (0.33 s between the samples around it, "
                   "longer than max_gap_s=0.3 s)"], notes


def _trial(tmp_path, trial_id: str, subject: str, visit: str, seed: int):
    info = TrialInfo(trial_id=trial_id, subject_id=subject, manifest={"visit": visit})
    ctx = StageContext(trial=info, out_dir=tmp_path)
    m, _ = walker_markers(5.0, rate_hz=30.0, seed=seed, noise_m=0.002)
    gait = GaitAnalysis().run(ctx, markers=m)["gait"]
    return info, ReportFolder().run(ctx, gait=gait, markers=m)["receipt"]


@pytest.fixture
def cohort(tmp_path):
    receipts = [_trial(tmp_path, "S2_T1", "S2", "1", 1), _trial(tmp_path, "S1_T3", "S1", "10", 2),
                _trial(tmp_path, "S1_T2", "S1", "2", 3)]
    ReportFolder().finalize_cohort(tmp_path, receipts, [{"trial": "S3_T1", "subject": "S3", "node": "identify",
                                                         "error": "ValueError: no markers"}])
    return tmp_path


def test_cohort_is_per_subject_in_visit_order(cohort) -> None:
    order = ["S1_T2", "S1_T3", "S2_T1"]  # subject, then visit 2 before visit 10
    rows = json.loads((cohort / "cohort_summary.json").read_text())["trials"]
    assert [r["trial"] for r in rows] == order
    csv = (cohort / "cohort_summary.csv").read_text().splitlines()
    assert [ln.split(",")[0] for ln in csv[1:4]] == order and csv[4].startswith("S3_T1,S3,")
    page = (cohort / "cohort.html").read_text()
    assert [page.index(f'href="{t}/report.html"') for t in order] == sorted(page.index(f'href="{t}/report.html"')
                                                                             for t in order)
    assert page.index("Subject S1 (2 trials)") < page.index("S1_T2") < page.index("Subject S2 (1 trial)")


def test_cohort_headings_have_units_and_the_reports_decimals(cohort) -> None:
    rows = {r["trial"]: r for r in json.loads((cohort / "cohort_summary.json").read_text())["trials"]}
    page = (cohort / "cohort.html").read_text()
    for heading in ("Cadence (steps/min)", "Speed (m/s)", "Stance (% cycle)", "Knee peak flexion L (deg)",
                    "Gap-filled positions (%)"):
        assert f"<th>{heading}</th>" in page
    assert "cadence_steps_per_min" not in page and "<th>failed at</th>" in page
    r = rows["S1_T2"]
    # the cells as the trial's report.html writes them: cadence 1 decimal, speed 2, lengths 3, %-values 1
    for value in (f"{r['cadence_steps_per_min']:.1f}", f"{r['speed_m_per_s']:.2f}", f"{r['stride_length_m']:.3f}",
                  f"{r['stance_pct']:.1f}", f"{100 * r['filled_fraction']:.1f}"):
        assert f"<td>{value}</td>" in page
    assert f"<td>{r['cadence_steps_per_min']:.3f}</td>" not in page
    # the CSV keeps full values for spreadsheets
    csv = (cohort / "cohort_summary.csv").read_text()
    assert repr(r["cadence_steps_per_min"]) in csv or str(r["cadence_steps_per_min"]) in csv


def test_a_value_that_rounds_to_zero_has_no_sign() -> None:
    from kinegait.stages.dispatch.report_folder import _fmt

    assert _fmt(-0.008, 1) == "0.0" and _fmt(-0.05, 1) == "-0.1" and _fmt(0.04, 1) == "0.0"
    assert _fmt(None) == _fmt(float("nan")) == "&ndash;"


def test_no_knee_peak_from_a_swing_with_a_knee_gap(tmp_path) -> None:
    """The knee marker lost for 0.4 s in one left swing (an unfilled gap): that stride's largest knee
    angle left is not its peak flexion (a hemiparetic trial read 51.7 deg against the truth's 58.4), so
    the stride has none, says why, and the side's mean comes from the other strides."""
    ctx = StageContext(trial=TrialInfo(trial_id="t", subject_id="S1"), out_dir=tmp_path)
    m, _ = walker_markers(6.0, rate_hz=30.0)
    full = GaitAnalysis().run(ctx, markers=m)["gait"].report
    stride = [s for s in full["strides"] if s["side"] == "L"][1]
    t_off = stride["start_s"] + stride["stance_s"]
    t = np.asarray(m.time_s)
    pos = np.array(m.position_m)
    pos[(t > t_off + 0.02) & (t < t_off + 0.42), m.labels.index("L_KNE")] = np.nan
    filled = BezierFill().run(ctx, markers=m.replace(position_m=pos))["markers"]
    rep = GaitAnalysis().run(ctx, markers=filled)["gait"].report
    hit = [s for s in rep["strides"] if s["side"] == "L" and abs(s["start_s"] - stride["start_s"]) < 0.02]
    assert len(hit) == 1 and hit[0]["knee_peak_flexion_deg"] is None
    assert any(n.startswith(f"L stride at {stride['start_s']:.2f} s: no knee peak flexion") for n in rep["quality"]["notes"])
    others = [s["knee_peak_flexion_deg"] for s in rep["strides"] if s["side"] == "L" and s is not hit[0]]
    assert others and all(p is not None for p in others)
    stat = rep["summary"]["per_side"]["knee_peak_flexion_deg"]["L"]
    assert stat["n"] == len(others) and stat["mean"] == pytest.approx(np.mean(others))
    # the right side, untouched, keeps every stride's peak
    assert all(s["knee_peak_flexion_deg"] is not None for s in rep["strides"] if s["side"] == "R")


def test_a_knee_gap_after_the_seen_peak_keeps_the_peak(tmp_path) -> None:
    """spatiotemporal 6: an unfilled knee gap from terminal swing (after the peak) into the next stance
    left the peak itself seen; version 5 dropped it and the side's mean lost a valid stride."""
    ctx = StageContext(trial=TrialInfo(trial_id="t", subject_id="S1"), out_dir=tmp_path)
    m, _ = walker_markers(6.0, rate_hz=30.0)
    full = GaitAnalysis().run(ctx, markers=m)["gait"].report
    stride = [s for s in full["strides"] if s["side"] == "L"][1]
    t = np.asarray(m.time_s)
    pos = np.array(m.position_m)
    pos[(t > stride["end_s"] - 0.10) & (t < stride["end_s"] + 0.32), m.labels.index("L_KNE")] = np.nan
    filled = BezierFill().run(ctx, markers=m.replace(position_m=pos))["markers"]
    rep = GaitAnalysis().run(ctx, markers=filled)["gait"].report
    hit = [s for s in rep["strides"] if s["side"] == "L" and abs(s["start_s"] - stride["start_s"]) < 0.02]
    assert len(hit) == 1
    assert hit[0]["knee_peak_flexion_deg"] == pytest.approx(stride["knee_peak_flexion_deg"], abs=0.5)


def test_knee_peak_deg_needs_the_peak_seen_in_the_swing() -> None:
    from kinegait.stages.analyze.spatiotemporal import knee_peak_deg

    x = np.linspace(0, 100, 101)
    curve = 10 + 50 * np.exp(-(((x - 72) / 12) ** 2))  # one swing peak of 60 deg at 72 %
    swing = x >= 60
    assert knee_peak_deg(curve, swing) == pytest.approx(60.0)
    after = curve.copy()
    after[90:] = np.nan  # missing after the peak
    assert knee_peak_deg(after, swing) == pytest.approx(60.0)
    over = curve.copy()
    over[65:80] = np.nan  # the peak in the gap: the largest value left (at the gap's edge) is not it
    assert knee_peak_deg(over, swing) is None
    stance_only = curve.copy()
    stance_only[60:] = np.nan  # no swing seen: the stance's largest value is no swing peak
    assert knee_peak_deg(stance_only, swing) is None
    assert knee_peak_deg(np.full(101, np.nan), swing) is None
