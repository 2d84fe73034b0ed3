"""report-folder: per-trial files (JSON, HTML, C3D, TRC, CSV), cohort summary, contract."""

from __future__ import annotations

import json

import ezc3d
import numpy as np
from kinegait.stages.analyze.gait_analysis import GaitAnalysis
from kinegait.stages.common.walker import walker_markers
from kinegait.stages.dispatch.report_folder import ReportFolder, normative_knee

from kinegait.artifacts import DispatchReceipt
from kinegait.gait_report import GaitReport
from kinegait.stage import StageContext
from kinegait.testing import StageContractTests
from kinegait.trial import TrialInfo


def _run(tmp_path, trial_id: str, **walker):
    info = TrialInfo(trial_id=trial_id, subject_id="S1", manifest={"condition": "baseline"})
    ctx = StageContext(trial=info, out_dir=tmp_path)
    m, _ = walker_markers(5.0, rate_hz=30.0, **walker)
    gait = GaitAnalysis().run(ctx, markers=m)["gait"]
    rc = ReportFolder().run(ctx, gait=gait, markers=m)["receipt"]
    return info, rc, gait, m


def test_trial_folder(tmp_path) -> None:
    _info, rc, gait, m = _run(tmp_path, "trial-1")
    folder = tmp_path / "trial-1"
    assert isinstance(rc, DispatchReceipt) and rc.destination == str(folder)
    assert {i["kind"] for i in rc.items} == {"gait.json", "csv", "html", "c3d", "trc"}
    rep = GaitReport.model_validate_json((folder / "gait.json").read_text())
    assert rep.trial == "trial-1" and rep.subject == "S1" and rep.manifest == {"condition": "baseline"}
    assert len(rep.events) == len(gait.report["events"]) > 4
    page = (folder / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 2  # knee cycle + heel trajectories, embedded
    assert "http://" not in page and "https://" not in page  # viewable offline
    assert "Symmetry" in page or "SI (%)" in page
    # C3D: mm, labels, events as Foot Strike / Foot Off with Left/Right contexts
    c = ezc3d.c3d(str(folder / "trajectories.c3d"))
    assert c["parameters"]["POINT"]["LABELS"]["value"] == list(m.labels)
    pts = c["data"]["points"]
    np.testing.assert_allclose(pts[:3, 5, 10] / 1000.0, m.position_m[10, 5], atol=1e-4)
    labels = c["parameters"]["EVENT"]["LABELS"]["value"]
    assert set(labels) == {"Foot Strike", "Foot Off"} and len(labels) == len(rep.events)
    times = np.asarray(c["parameters"]["EVENT"]["TIMES"]["value"])[1]
    np.testing.assert_allclose(sorted(times), sorted(e.time_s for e in rep.events), atol=1e-4)
    trc = (folder / "trajectories.trc").read_text().splitlines()
    assert trc[2].split("\t")[2] == str(m.time_s.size) and "R_HEE" in trc[3]
    csv_lines = (folder / "spatiotemporal.csv").read_text().splitlines()
    assert csv_lines[0].startswith("kind,side,start_s")
    assert len(csv_lines) == 1 + len(rep.steps) + len(rep.strides)
    assert not list(folder.glob(".*tmp*"))  # no temporary files left behind


def test_cohort_summary(tmp_path) -> None:
    receipts = [_run(tmp_path, "a")[:2], _run(tmp_path, "b", stride_length_m=1.1)[:2]]
    ReportFolder().finalize_cohort(tmp_path, receipts)
    rows = json.loads((tmp_path / "cohort_summary.json").read_text())["trials"]
    assert [r["trial"] for r in rows] == ["a", "b"]
    assert rows[0]["stride_length_m"] > rows[1]["stride_length_m"]
    csv = (tmp_path / "cohort_summary.csv").read_text().splitlines()
    assert csv[0].startswith("trial,subject,condition") and len(csv) == 3
    assert 'href="a/report.html"' in (tmp_path / "cohort.html").read_text()


def test_cohort_summary_names_the_trials_not_reported(tmp_path) -> None:
    """A trial the run could not report is listed with its failed node and error in all three
    cohort files (before, the summary read "(1 trials)" as if the cohort were complete)."""
    receipts = [_run(tmp_path, "a")[:2]]
    failures = [{"trial": "b", "subject": "S02", "node": "identify", "error": "ValueError: frame 12: no markers"}]
    ReportFolder().finalize_cohort(tmp_path, receipts, failures)
    summary = json.loads((tmp_path / "cohort_summary.json").read_text())
    assert [r["trial"] for r in summary["trials"]] == ["a"] and summary["not_reported"] == failures
    csv = (tmp_path / "cohort_summary.csv").read_text().splitlines()
    assert csv[0].endswith(",error") and len(csv) == 3
    assert csv[2].startswith("b,S02,") and csv[2].endswith("identify: ValueError: frame 12: no markers")
    page = (tmp_path / "cohort.html").read_text()
    assert "(1 trial, 1 not reported)" in page and "Not reported (1 trial)" in page and "frame 12: no markers" in page
    assert "<td>S02</td>" in page
    # a failure without a subject (a plugin's caller from before the key): an empty cell
    ReportFolder().finalize_cohort(tmp_path, receipts, [{"trial": "c", "node": "source", "error": "OSError"}])
    assert (tmp_path / "cohort_summary.csv").read_text().splitlines()[2].startswith("c,,")
    ReportFolder().finalize_cohort(tmp_path, receipts)  # nothing failed: no error column, no section
    assert not (tmp_path / "cohort_summary.csv").read_text().splitlines()[0].endswith(",error")
    assert "Not reported" not in (tmp_path / "cohort.html").read_text()


def test_normative_band_shape() -> None:
    mean, sd = normative_knee()
    assert mean.shape == (101,) and 55 < mean.max() < 70 and 60 < np.argmax(mean) < 80
    assert (sd > 0).all()


class TestReportFolderContract(StageContractTests):
    stage_class = ReportFolder


def test_reused_figures_draw_what_fresh_ones_draw(tmp_path) -> None:
    """Figures are built once per thread and reused (the knee panels over a cached background):
    a trial's page after another trial's is byte for byte the page a fresh process draws."""
    from kinegait.stages.dispatch.report_folder import clear_figure_cache, render_html

    def page(trial_id: str, **walker) -> str:
        _info, _rc, gait, m = _run(tmp_path, trial_id, **walker)
        return render_html(gait.report, np.asarray(gait.cycle_knee_deg), m)

    clear_figure_cache()
    fresh = page("a")
    other = page("b", stride_length_m=1.1, stance_frac=(0.55, 0.65), noise_m=0.004, seed=3)
    assert other != fresh
    again = page("a")  # the cached figures, after trial b's artists
    assert again == fresh
    assert "Strides: left " in fresh


def test_nice_limits_round_out_and_repeat() -> None:
    from kinegait.stages.dispatch.report_folder import nice_limits

    lo, hi, step = nice_limits(0.03, 3.61, 8)
    assert lo <= 0.03 and hi >= 3.61 and step == 0.5
    assert hi - lo < 3.58 * 1.2  # rounded to a fifth of the step, not to whole steps
    # similar walks share the limits (one cached figure background), different ones do not
    assert nice_limits(0.05, 3.60, 8) == (lo, hi, step)
    assert nice_limits(0.0, 7.2, 8) != (lo, hi, step)
    assert nice_limits(0.018, 0.21, 4)[2] == 0.05
    assert nice_limits(1.0, 1.0, 4)[0] < 1.0 < nice_limits(1.0, 1.0, 4)[1]  # a flat trace still gets a range


def test_heel_figure_names_an_ankle_stand_in(tmp_path) -> None:
    from kinegait.stages.dispatch.report_folder import render_html

    _info, _rc, gait, m = _run(tmp_path, "no-heel")
    pos = np.array(m.position_m)
    pos[:, m.labels.index("L_HEE")] = np.nan
    page = render_html(gait.report, np.asarray(gait.cycle_knee_deg), m.model_copy(update={"position_m": pos}))
    assert "The L heel was never seen: the ankle marker is drawn instead." in page
    assert "heel was never seen" not in render_html(gait.report, np.asarray(gait.cycle_knee_deg), m)


def test_gait_json_is_readable_json_with_one_event_per_line(tmp_path) -> None:
    from kinegait.stages.common.exporters import json_text

    _info, _rc, gait, _m = _run(tmp_path, "j")
    text = (tmp_path / "j" / "gait.json").read_text()
    rep = json.loads(text)
    assert text == json_text(rep)
    lines = text.splitlines()
    n_events = sum(1 for ln in lines if ln.lstrip().startswith('{"side"') and '"kind"' in ln)
    assert n_events == len(rep["events"]) == len(gait.report["events"])
    odd = {"a": [], "b": {}, "c": {"d": [1.5, None]}, "e": [{"f": "g"}], "h": "i"}
    assert json.loads(json_text(odd)) == odd
