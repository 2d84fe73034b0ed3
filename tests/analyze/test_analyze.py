"""Analyze: resampling, knee angle geometry, event detectors, spatio-temporal analysis, contracts, real data."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.analyze.events_desailly import DesaillyEvents, desailly_events
from kinegait.stages.analyze.events_gradient import GradientEvents, gradient_events
from kinegait.stages.analyze.events_oconnor import OConnorEvents
from kinegait.stages.analyze.events_zeni import ZeniEvents, zeni_events
from kinegait.stages.analyze.gait_analysis import GaitAnalysis, detect_events
from kinegait.stages.analyze.spatiotemporal import SpatioTemporal, flat_foot_position, symmetry_index
from kinegait.stages.common.gaitprep import clear_prepared, prepare
from kinegait.stages.common.sagittal import knee_angle_deg, parabolic_vertex, resample_uniform
from kinegait.stages.common.walker import WalkerParams, to_camera, walk, walker_markers

from kinegait.artifacts import GaitEvents, Markers
from kinegait.gait_report import GaitReport
from kinegait.stage import StageContext
from kinegait.testing import StageContractTests
from kinegait.trial import TrialInfo

CTX = StageContext(trial=TrialInfo(trial_id="t", subject_id="s"))


def _markers_of(w: dict, camera: bool = False, direction: int = 1) -> Markers:
    n = w["time_s"].size
    pos = to_camera(w["position_m"], direction=direction) if camera else w["position_m"]
    return Markers(labels=list(walker_markers(1.0)[0].labels), time_s=w["time_s"], position_m=pos,
                   centroid_px=np.full((n, 14, 2), np.nan, np.float32), confidence=np.ones((n, 14), np.float32),
                   filled=np.zeros((n, 14), bool), valid=np.ones(n, bool), frame="camera" if camera else "lab",
                   vertical_axis="-Y" if camera else "+Z",
                   progression_axis=("+X" if direction > 0 else "-X") if camera else "+X")


def _event_errors(det: list[dict], truth: list[dict], tol: float = 0.15) -> tuple[dict[str, list[float]], int]:
    errs: dict[str, list[float]] = {"heel_strike": [], "toe_off": []}
    for t in truth:
        c = [d["time_s"] - t["time_s"] for d in det if d["side"] == t["side"] and d["kind"] == t["kind"]
             and abs(d["time_s"] - t["time_s"]) <= tol]
        if c:
            errs[t["kind"]].append(min(c, key=abs))
    return errs, sum(len(v) for v in errs.values())


# --------------------------------------------------------------------------- numpy functions
def test_knee_angle_geometry() -> None:
    hip = np.array([[0.0, 0.0, 1.0]] * 4)
    knee = np.array([[0.0, 0.0, 0.5]] * 4)
    # straight, 90 deg flexion (shank pointing backward), 30 deg flexion, 10 deg hyper-extension
    ang = np.radians([0.0, 90.0, 30.0, -10.0])
    ankle = knee + 0.5 * np.stack([-np.sin(ang), np.zeros(4), -np.cos(ang)], -1)
    got = knee_angle_deg(hip, knee, ankle, "+Z", "+X")
    np.testing.assert_allclose(got, [0.0, 90.0, 30.0, -10.0], atol=1e-9)
    # same leg seen walking the other way (progression -X) and in camera axes (Y down)
    mirrored = knee_angle_deg(hip * [-1, 1, 1], knee * [-1, 1, 1], ankle * [-1, 1, 1], "+Z", "-X")
    np.testing.assert_allclose(mirrored, got, atol=1e-9)
    cam = lambda p: np.stack([p[:, 0], -p[:, 2], p[:, 1] + 3], -1)  # noqa: E731
    np.testing.assert_allclose(knee_angle_deg(cam(hip), cam(knee), cam(ankle), "-Y", "+X"), got, atol=1e-9)


def test_knee_angle_matches_walker_truth() -> None:
    w = walk(WalkerParams(rate_hz=100.0))
    m = _markers_of(w)
    got = GaitAnalysis().run(CTX, markers=m)["gait"].report["knee_angle"]
    est = np.array([np.nan if x is None else x for x in got["R"]])
    ref = np.interp(got["time_s"], w["time_s"], w["knee_angle_deg"][:, 1])
    ok = np.isfinite(est)
    assert ok.mean() > 0.95
    assert np.sqrt(np.mean((est[ok] - ref[ok]) ** 2)) < 0.1


def test_resample_on_real_timestamps() -> None:
    t = np.r_[np.arange(10) / 30.0, (np.arange(10) + 14) / 30.0]  # 4 frames dropped
    pos = np.zeros((t.size, 1, 3))
    pos[:, 0, 0] = 2.0 * t  # 2 m/s
    r = resample_uniform(t, pos, np.zeros((t.size, 1), bool), np.ones(t.size, bool), 100.0, max_gap_s=0.3)
    assert r.time_s[1] - r.time_s[0] == pytest.approx(0.01)
    assert r.time_s[-1] == pytest.approx(t[-1], abs=0.01)
    np.testing.assert_allclose(r.position_m[:, 0, 0], 2.0 * r.time_s, atol=1e-9)
    # a time gap longer than max_gap_s is not bridged
    r2 = resample_uniform(t, pos, np.zeros((t.size, 1), bool), np.ones(t.size, bool), 100.0, max_gap_s=0.1)
    inside = (r2.time_s > t[9] + 0.01) & (r2.time_s < t[10] - 0.01)
    assert np.isnan(r2.position_m[inside, 0, 0]).all()
    with pytest.raises(ValueError, match="frame 3"):
        resample_uniform(np.array([0, 0.1, 0.2, 0.2]), np.zeros((4, 1, 3)), np.zeros((4, 1), bool),
                         np.ones(4, bool))


def test_prepare_is_shared_by_content_and_read_only() -> None:
    w = walk(WalkerParams(rate_hz=30.0, duration_s=4.0, seed=1))
    m = _markers_of(w)
    a = prepare(m, 100.0, 0.3)
    # another object of the same content (as the events and analysis nodes each read the product)
    b = prepare(m.model_copy(update={"position_m": np.array(m.position_m, copy=True)}), 100.0, 0.3)
    assert b is a
    with pytest.raises(ValueError, match="read-only"):
        a.h[0, 0] = 0.0
    # any change of what prepare reads gives a new result, equal to a fresh computation
    moved = np.array(m.position_m, copy=True)
    moved[:, :, 0] += 0.5
    c = prepare(m.model_copy(update={"position_m": moved}), 100.0, 0.3)
    assert c is not a
    np.testing.assert_allclose(c.h, a.h + 0.5, atol=1e-9)
    assert prepare(m, 50.0, 0.3).time_s.size < a.time_s.size
    clear_prepared()
    fresh = prepare(m, 100.0, 0.3)
    assert fresh is not a
    np.testing.assert_array_equal(fresh.h, a.h)
    assert prepare(m.model_copy(update={"progression_axis": "-X"}), 100.0, 0.3).h[10, 0] == pytest.approx(-a.h[10, 0])


def test_parabolic_vertex_subsample() -> None:
    x = np.arange(10.0)
    y = -((x - 4.3) ** 2)
    assert parabolic_vertex(y, 4) == pytest.approx(4.3)


def test_symmetry_index_and_flat_foot() -> None:
    assert symmetry_index(1.1, 0.9) == pytest.approx(20.0)
    assert symmetry_index(None, 1.0) is None
    t = np.arange(100) / 100.0
    h = np.where(t < 0.3, 0.5 * t, 0.15) + np.where(t > 0.7, 0.8 * (t - 0.7), 0)
    assert flat_foot_position(t, h, 0.0, 1.0, 0.1) == pytest.approx(0.15)


# --------------------------------------------------------------------------- event detectors
@pytest.mark.parametrize(("method", "hs_mae_ms", "to_mae_ms"), [
    ("gradient", 10.0, 15.0), ("zeni", 45.0, 15.0), ("desailly", 45.0, 20.0)])
def test_events_on_generated_gait(method: str, hs_mae_ms: float, to_mae_ms: float) -> None:
    """30 Hz, 2 mm noise. Zeni and Desailly find heel strikes early (at the heel's forward
    extreme, before the landing), about 35-40 ms here and on the real trials alike."""
    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0, noise_m=0.002, seed=3))
    det = detect_events(_markers_of(w), method)  # type: ignore[arg-type]
    errs, n = _event_errors(det, w["events"])
    assert n >= len(w["events"]) - 2  # an event at the very edge may be unobservable
    assert np.mean(np.abs(errs["heel_strike"])) * 1000 < hs_mae_ms
    assert np.mean(np.abs(errs["toe_off"])) * 1000 < to_mae_ms
    assert len(det) <= len(w["events"])  # no spurious detections


def test_every_event_plugin_is_an_event_detector_and_walks_alike() -> None:
    """The built-in ``events-*`` plugins are one family (``stages.common.events.EventDetector``):
    every built-in analyze plugin with an ``events`` output subclasses it and extends
    ``EventConfig``, and on one generated walk seen from either direction finds both sides' heel
    strikes and toe offs, each within 150 ms of the walk's truth (O'Connor's are 60-95 ms early
    on this walker; the accuracy of each is tested on its own). Third-party detectors may
    subclass AnalyzeStage directly; the framework does not require the family base."""
    from kinegait.stages.common.events import EventConfig, EventDetector

    from kinegait.registry import registry
    from kinegait.schema import builtin_plugins

    classes = {n: registry.try_get(n)[0] for n in builtin_plugins()}
    names = [n for n, c in classes.items() if c is not None and c.kind == "analyze" and "events" in c.outputs]
    assert {"events-gradient", "events-zeni", "events-desailly", "events-oconnor"} <= set(names)
    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0, noise_m=0.001, seed=5))
    for name in names:
        cls = classes[name]
        assert cls is not None and issubclass(cls, EventDetector) and issubclass(cls.Config, EventConfig), name
        for direction in (1, -1):
            ev = cls({}).run(CTX, markers=_markers_of(w, camera=True, direction=direction))["events"]
            got = [e.model_dump() for e in ev.events]
            _errs, n = _event_errors(got, w["events"])
            assert {(e["side"], e["kind"]) for e in got} == {(s, k) for s in "LR" for k in ("heel_strike", "toe_off")}, name
            assert n >= len(w["events"]) - 2, (name, direction, n, len(w["events"]))
            assert ev.method == name


def test_run_gradient_is_kept_for_earlier_callers() -> None:
    from kinegait.stages.analyze.events_gradient import GradientConfig, run_gradient

    m = _markers_of(walk(WalkerParams(rate_hz=30.0, duration_s=4.0, seed=2)))
    ev = GradientEvents({}).run(CTX, markers=m)["events"]
    got = run_gradient(m, GradientConfig())
    assert len(got) >= 4 and [(e["side"], e["kind"], e["time_s"]) for e in got] == [
        (e.side, e.kind, e.time_s) for e in ev.events]


def test_walker_feet_leave_the_ground_moving() -> None:
    """At toe off real heels move at ~62 % and toe markers at ~27 % of their forward-speed range
    (25th-95th percentile; realgait trials at native rates); version 1 of the walker had ~5 %."""
    def ratio_at_toe_off(w: dict, j: int) -> float:
        t = w["time_s"]
        g = np.gradient(w["position_m"][:, j, 0], t)
        lo, hi = np.percentile(g, 25), np.percentile(g, 95)
        to = [e["time_s"] for e in w["events"] if e["side"] == "R" and e["kind"] == "toe_off"]
        return float(np.median([(np.interp(x, t, g) - lo) / (hi - lo) for x in to]))

    w = walk(WalkerParams(rate_hz=200.0, duration_s=5.0))
    heel, toe = ratio_at_toe_off(w, 5), ratio_at_toe_off(w, 6)
    assert 0.45 < heel < 0.8 and 0.15 < toe < 0.4
    old = walk(WalkerParams(rate_hz=200.0, duration_s=5.0, take_off="rest", to_pitch_deg=35.0))
    assert ratio_at_toe_off(old, 5) < 0.1


def test_gradient_regrouping_drops_a_blip_after_the_landing() -> None:
    """A 1.2 cm marker jump 50 ms after a landing (above the threshold for 3 samples) must not
    move the landing onto itself: swing-first regrouping (version 1, stance-first, did)."""
    from kinegait.stages.analyze.events_gradient import swing_segments

    t = np.arange(0, 2, 0.01)
    h = np.where(t < 0.5, 0, np.where(t < 0.9, (t - 0.5) / 0.4, 1.0)) + 0.012 * np.clip((t - 0.95) / 0.03, 0, 1)
    h = np.where(t > 1.5, h + (t - 1.5) / 0.4, h)
    assert swing_segments(t, h, 0.11, swing_first=True)[2][0] == (50, 91)
    assert swing_segments(t, h, 0.11, swing_first=False)[2][0] == (50, 98)


def test_gradient_sees_a_landing_in_the_first_samples() -> None:
    """The recording starts 60 ms (two frames) before a heel strike: the landing is bracketed by
    data and found."""
    w = walk(WalkerParams(rate_hz=30.0, duration_s=3.0, start_phase_s=0.06))
    tr = prepare(_markers_of(w))
    hs = [e["time_s"] for e in gradient_events(tr) if e["side"] == "R" and e["kind"] == "heel_strike"]
    assert abs(hs[0] - 0.06) < 1 / 30
    assert GradientEvents({"edge_swing_m": 0.025, "regroup_order": "stance-first"}).config.edge_swing_m == 0.025


def test_gradient_refuses_landings_not_bracketed_by_data() -> None:
    """kinegait demo, S02_T01: the recording started in mid-stance and the heel's first frame sat
    2 cm behind (identification noise); version 3 took the edge for the end of a swing and
    reported a heel strike at t = 0.02 s. A landing within 1.5 frames of the data's start is
    not bracketed by data and is refused since version 4, also a true one 30 ms into the
    recording (edge_guard_frames = 0 restores version 3)."""
    w = walk(WalkerParams(rate_hz=30.0, duration_s=3.0, start_phase_s=-0.3))  # right foot in stance at t = 0
    m = _markers_of(w)
    pos = np.array(m.position_m, copy=True)
    pos[0, m.labels.index("R_HEE"), 0] -= 0.02
    tr = prepare(m.replace(position_m=pos))
    first_r = next(e["time_s"] for e in w["events"] if e["side"] == "R")
    assert all(e["time_s"] > first_r - 0.05 for e in gradient_events(tr) if e["side"] == "R")
    v3 = _hs(gradient_events(tr, edge_guard_frames=0.0))
    assert v3[0] < 1 / 30  # the spurious landing version 3 reported
    assert _hs(GradientEvents({"edge_guard_frames": 0}).run(CTX, markers=m.replace(position_m=pos))["events"]
               .model_dump()["events"]) == pytest.approx(v3)
    # a true landing 30 ms into the recording: not bracketed either; version 3 saw it (its edge
    # rule, edge_swing_m 0.01), version 1 (edge_swing_m = min_swing_m / 4) did not
    w = walk(WalkerParams(rate_hz=30.0, duration_s=3.0, start_phase_s=0.03))
    tr = prepare(_markers_of(w))
    assert _hs(gradient_events(tr))[0] > 1.0
    assert abs(_hs(gradient_events(tr, edge_guard_frames=0.0))[0] - 0.03) < 1 / 30
    assert _hs(gradient_events(tr, swing_first=False, edge_swing_m=None, edge_guard_frames=0.0))[0] > 1.0


def test_bracketed_keeps_events_inside_runs_of_data() -> None:
    from kinegait.stages.common.events import bracketed

    t = np.arange(0, 1.0, 0.01)
    y = np.ones_like(t)
    y[40:50] = np.nan  # runs [0, 0.39] and [0.5, 0.99] s
    times = [0.01, 0.05, 0.36, 0.38, 0.52, 0.6, 0.97]
    assert bracketed(times, t, y, 0.05) == [0.05, 0.6]
    assert bracketed(times, t, y, 0.05, 0.0) == [0.05, 0.36, 0.38, 0.6, 0.97]
    assert bracketed(times, t, y, 0.0, 0.03) == [0.01, 0.05, 0.36, 0.52, 0.6]
    assert bracketed(times, t, y, 0.0) == times
    assert bracketed([0.45], t, y, 0.001) == []  # inside the gap: no data at all


def test_peak_detectors_refuse_extrema_at_the_edge_of_a_gap() -> None:
    """The foot's markers reappear after a gap 30-45 ms before a toe off: an extremum found within
    1.5 frames of where the data resume is not bracketed by data (zeni and desailly took the
    spline's end there for the toe's minimum; events-oconnor version 1 also saw missing data
    as -inf, so the first samples after a gap could make a peak); version 2 refuses them."""
    from kinegait.stages.analyze.events_oconnor import oconnor_events

    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0, seed=4))
    m = _markers_of(w)
    to_l = [e["time_s"] for e in w["events"] if e["side"] == "L" and e["kind"] == "toe_off"][1]
    for fn, before_to in ((zeni_events, 0.03), (desailly_events, 0.03), (oconnor_events, 0.045)):
        pos = np.array(m.position_m, copy=True)
        gap = (w["time_s"] > to_l - 0.5) & (w["time_s"] < to_l - before_to)
        pos[np.ix_(gap, [m.labels.index("L_TOE"), m.labels.index("L_HEE")])] = np.nan
        tr = prepare(m.replace(position_m=pos))
        after = float(w["time_s"][np.flatnonzero(gap)[-1] + 1])  # where the data resume

        def at_edge(events: list[dict], after: float = after) -> list[dict]:
            return [e for e in events if e["side"] == "L" and after - 1e-9 <= e["time_s"] < after + 0.05]

        assert at_edge(fn(tr, edge_guard_frames=0.0)), fn.__name__  # version 1
        assert not at_edge(fn(tr)), fn.__name__
    for cls in (ZeniEvents, DesaillyEvents, OConnorEvents):
        assert cls.version == "2" and cls({"edge_guard_frames": 0}).config.edge_guard_frames == 0
    # the guard came with events-gradient 4 and gait-analysis 3 (later versions keep it)
    assert int(GradientEvents.version) >= 4 and int(GaitAnalysis.version) >= 3


def _hs(events: list[dict], side: str = "R") -> list[float]:
    return [e["time_s"] for e in events if e["side"] == side and e["kind"] == "heel_strike"]


def test_gradient_ankle_standing_in_for_the_heel_lands_earlier() -> None:
    """Without heel markers the ankle gives the landing; version 3 uses its own, higher threshold
    (the ankle still moves while the foot rolls flat), version 2 the heel's (later landings)."""
    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0, seed=5))
    m = _markers_of(w)
    pos = np.array(m.position_m, copy=True)
    pos[:, [m.labels.index("R_HEE"), m.labels.index("L_HEE")]] = np.nan
    tr = prepare(m.replace(position_m=pos))
    v3, v2 = _hs(gradient_events(tr)), _hs(gradient_events(tr, hs_ankle_threshold_ratio=None))
    same = gradient_events(tr, hs_ankle_threshold_ratio=0.11)
    assert len(v3) == len(v2) >= 3
    assert all(a < b for a, b in zip(v3, v2, strict=True))
    np.testing.assert_allclose(_hs(same), v2)
    # with heel markers the ankle threshold is not used
    full = prepare(m)
    assert gradient_events(full) == gradient_events(full, hs_ankle_threshold_ratio=None)
    assert GradientEvents({"hs_ankle_threshold_ratio": None}).config.hs_ankle_threshold_ratio is None
    # the default analysis node follows (gait-analysis version 2); version 1 through gradient_version "2"
    noheel = m.replace(position_m=pos)
    np.testing.assert_allclose(_hs(detect_events(noheel, "gradient")), v3)
    np.testing.assert_allclose(_hs(detect_events(noheel, "gradient", gradient_version="2")), v2)
    assert GaitAnalysis({"gradient_version": "2"}).config.gradient_version == "2"


def test_events_independent_of_frame_and_direction() -> None:
    w = walk(WalkerParams(rate_hz=30.0, duration_s=4.0))
    lab = gradient_events(prepare(_markers_of(w)))
    for direction in (1, -1):
        cam = gradient_events(prepare(_markers_of(w, camera=True, direction=direction)))
        assert [(e["side"], e["kind"]) for e in cam] == [(e["side"], e["kind"]) for e in lab]
        np.testing.assert_allclose([e["time_s"] for e in cam], [e["time_s"] for e in lab], atol=1e-6)


def test_subframe_refinement_helps_zeni() -> None:
    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0))
    tr = prepare(_markers_of(w), rate_hz=30.0)  # no upsampling: only the parabola can help
    e_ref, _ = _event_errors(zeni_events(tr, refine=True), w["events"])
    e_raw, _ = _event_errors(zeni_events(tr, refine=False), w["events"])
    assert np.mean(np.abs(e_ref["heel_strike"])) < np.mean(np.abs(e_raw["heel_strike"]))


def test_desailly_needs_no_pelvis() -> None:
    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0))
    m = _markers_of(w)
    pos = np.array(m.position_m)
    pos[:, [1, 8]] = np.nan  # no hip markers
    m = m.replace(position_m=pos)
    assert zeni_events(prepare(m)) == []
    _errs, n = _event_errors(desailly_events(prepare(m)), w["events"])
    assert n >= len(w["events"]) - 2


# --------------------------------------------------------------------------- spatio-temporal
def test_spatiotemporal_asymmetric_gait() -> None:
    p = WalkerParams(rate_hz=30.0, duration_s=6.0, stance_frac=(0.58, 0.68), step_ratio_l=0.44, noise_m=0.001)
    w = walk(p)
    res = GaitAnalysis().run(CTX, markers=_markers_of(w))["gait"]
    rep = GaitReport.model_validate(res.report)
    s = rep.summary
    true_l, true_r = 0.44 * p.stride_length_m, 0.56 * p.stride_length_m
    assert s.per_side["step_length_m"]["L"].mean == pytest.approx(true_l, abs=0.01)
    assert s.per_side["step_length_m"]["R"].mean == pytest.approx(true_r, abs=0.01)
    assert s.symmetry_index_pct["step_length_m"] == pytest.approx((true_r - true_l) / (0.5 * (true_r + true_l)) * 100, abs=2.0)
    assert s.stride_length_m.mean == pytest.approx(p.stride_length_m, abs=0.01)
    assert s.stride_time_s.mean == pytest.approx(p.stride_time_s, abs=0.02)
    assert s.per_side["stance_pct"]["R"].mean > s.per_side["stance_pct"]["L"].mean + 5
    assert s.cadence_steps_per_min == pytest.approx(120 / p.stride_time_s, rel=0.03)
    assert s.speed_m_per_s == pytest.approx(p.stride_length_m / p.stride_time_s, rel=0.03)
    st = rep.strides[0]
    assert st.double_support_pct is not None and 10 < st.double_support_pct < 50
    assert st.phases_pct is not None and st.phases_pct["initial_swing"] == pytest.approx(st.stance_pct)
    # normalised knee curves: (side, stride, 101), consistent with the report
    cyc = np.asarray(res.cycle_knee_deg)
    assert cyc.shape[0] == 2 and cyc.shape[2] == 101
    assert rep.knee_cycle["R"].n == int(np.isfinite(cyc[1, :, 0]).sum())
    assert max(x for x in rep.knee_cycle["R"].mean if x is not None) == pytest.approx(
        w["knee_angle_deg"][:, 1].max(), abs=3.0)
    # the last heel strike of each side cannot start a stride: excluded, with a reason
    assert any("no following heel strike" in e.reason for e in rep.quality.excluded_strides)


def test_strides_on_filled_or_invalid_data_are_excluded() -> None:
    w = walk(WalkerParams(rate_hz=30.0, duration_s=6.0))
    m = _markers_of(w)
    filled = np.array(m.filled)
    valid = np.array(m.valid)
    t = np.asarray(m.time_s)
    filled[(t > 1.5) & (t < 2.5), :7] = True  # right leg filled for a second
    valid[t > 4.5] = False  # subject leaves the scene region
    res = GaitAnalysis().run(CTX, markers=m.replace(filled=filled, valid=valid))["gait"].report
    reasons = [e["reason"] for e in res["quality"]["excluded_strides"]]
    assert any("rests on gap-filled positions" in r for r in reasons)
    assert any("too few markers identified" in r for r in reasons)
    for s in res["strides"]:
        if s["side"] == "R":  # kept right strides rest on filled samples for at most 30 % of their time
            overlap = max(0.0, min(s["end_s"], 2.5) - max(s["start_s"], 1.5))
            assert overlap / s["duration_s"] <= 0.3


def test_spatiotemporal_node_uses_given_events() -> None:
    m, ev = walker_markers(5.0, rate_hz=30.0)
    got = SpatioTemporal().run(CTX, markers=m, events=GaitEvents(events=ev, method="truth"))["gait"].report
    assert got["provenance"]["events_method"] == "truth"
    assert [e["time_s"] for e in got["events"]] == pytest.approx([e.time_s for e in ev], abs=1e-4)


def test_gradient_vertical_variant_runs() -> None:
    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0))
    out = GradientEvents({"hs_signal": "vertical"}).run(CTX, markers=_markers_of(w))["events"]
    errs, _ = _event_errors([e.model_dump() for e in out.events], w["events"])
    assert len(errs["heel_strike"]) >= 6


# --------------------------------------------------------------------------- real data
def _load(path, tmp_path, rate_hz: float):
    from kinegait.stages.source.mocap import MocapSource

    from kinegait.store import TrialStore

    src = MocapSource({"target_rate_hz": rate_hz})
    info = TrialInfo(trial_id=path.stem)
    with TrialStore.create(tmp_path / f"{path.stem}.zarr", info) as st:
        src.materialize(StageContext(trial=info), str(path), st)
    store = TrialStore.open(tmp_path / f"{path.stem}.zarr")
    return src.load(store)["markers"], list(store.root["truth"].attrs["events"])


@pytest.mark.parametrize("subset", ["opencap", "c3dorg"])
def test_events_against_real_truth(realgait_dir, tmp_path, subset: str) -> None:
    """Gradient events at 30 Hz vs force-plate / C3D events (bounds the implementation meets)."""
    from kinegait.stages.fill.bezier import BezierFill

    hs, to, n_truth, n_found = [], [], 0, 0
    for p in sorted((realgait_dir / subset).glob("*.npz")):
        m, truth = _load(p, tmp_path, 30.0)
        m = BezierFill().fill(CTX, m)
        t_end = float(m.time_s[-1])
        truth = [e for e in truth if 0.05 < e["time_s"] < t_end - 0.05]  # landings at the edges are unobservable
        errs, n = _event_errors(detect_events(m, "gradient"), truth)
        hs += errs["heel_strike"]
        to += errs["toe_off"]
        n_truth += len(truth)
        n_found += n
    assert n_found / n_truth > 0.95
    assert np.mean(np.abs(hs)) * 1000 < 30.0
    assert np.mean(np.abs(to)) * 1000 < 20.0


def test_knee_against_real_reference(realgait_dir, tmp_path) -> None:
    from kinegait.stages.common.mocap_io import load_motion

    p = realgait_dir / "opencap" / "subject4_walkingTS1.npz"
    m, _ = _load(p, tmp_path, 30.0)
    rep = GaitAnalysis().run(CTX, markers=m)["gait"].report
    kt, kd = load_motion(p).knee_ref
    for k, s in enumerate("LR"):
        est = np.array([np.nan if x is None else x for x in rep["knee_angle"][s]])
        ref = np.interp(rep["knee_angle"]["time_s"], kt, kd[:, k])
        ok = np.isfinite(est)
        assert np.corrcoef(est[ok], ref[ok])[0, 1] > 0.99
        assert np.sqrt(np.mean((est[ok] - ref[ok]) ** 2)) < 5.0


# --------------------------------------------------------------------------- contracts
class TestGaitAnalysisContract(StageContractTests):
    stage_class = GaitAnalysis


class TestSpatioTemporalContract(StageContractTests):
    stage_class = SpatioTemporal


class TestGradientContract(StageContractTests):
    stage_class = GradientEvents


class TestZeniContract(StageContractTests):
    stage_class = ZeniEvents


class TestDesaillyContract(StageContractTests):
    stage_class = DesaillyEvents


class TestOConnorContract(StageContractTests):
    stage_class = OConnorEvents


def test_far_knee_uses_the_near_hip_when_hidden() -> None:
    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0))
    m = _markers_of(w)
    pos = np.array(m.position_m)
    pos[:, m.labels.index("L_HIP")] = np.nan  # the far hip is hidden by the trunk
    m = m.replace(position_m=pos)
    rep = GaitAnalysis().run(CTX, markers=m)["gait"].report
    est = np.array([np.nan if x is None else x for x in rep["knee_angle"]["L"]])
    ref = np.interp(rep["knee_angle"]["time_s"], w["time_s"], w["knee_angle_deg"][:, 0])
    ok = np.isfinite(est)
    assert ok.mean() > 0.95 and np.sqrt(np.mean((est[ok] - ref[ok]) ** 2)) < 1.0
    assert any("R_HIP marker stands in for L_HIP" in n for n in rep["quality"]["notes"])
    off = GaitAnalysis({"knee_hip_fallback": False}).run(CTX, markers=m)["gait"].report
    assert all(x is None for x in off["knee_angle"]["L"])


def test_knee_from_asis_markers_uses_the_estimated_hip_joint_centre() -> None:
    """Hip markers on the ASIS (most mocap marker sets): ~5 cm anterior and 7 cm above the joint
    centre. hip_marker='asis' shifts them back (Bell 1989) and recovers the joint-centre angle."""
    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0))
    m = _markers_of(w)
    pos = np.array(m.position_m)
    for s in ("L", "R"):
        j = m.labels.index(f"{s}_HIP")
        pos[:, j, 0] += 0.22 * 0.24  # the walker's hips are 0.24 m apart laterally
        pos[:, j, 2] += 0.30 * 0.24
    m = m.replace(position_m=pos)

    def rmse(cfg: dict) -> float:
        rep = GaitAnalysis(cfg).run(CTX, markers=m)["gait"].report
        d = []
        for k, s in enumerate("LR"):
            est = np.array([np.nan if x is None else x for x in rep["knee_angle"][s]])
            ref = np.interp(rep["knee_angle"]["time_s"], w["time_s"], w["knee_angle_deg"][:, k])
            d.append((est - ref)[np.isfinite(est)])
        return float(np.sqrt(np.mean(np.concatenate(d) ** 2)))

    assert rmse({"hip_marker": "asis"}) < 1.0
    assert rmse({}) > 3.0  # taken as trochanters, the ASIS read less flexion
    assert rmse({"hip_marker": "asis", "asis_distance_m": 0.24}) < 1.0


def test_asis_distance_is_not_taken_from_a_few_wrong_far_hip_labels() -> None:
    """Spatiotemporal 2: seen by a depth camera the far hip hides behind the trunk, and the few frames
    a far-hip label has may be another marker. One such label 1.19 m from the near hip (a render of
    realgait s06) was the inter-ASIS distance, and the knee angle came out ~80 deg off."""
    from kinegait.stages.analyze.spatiotemporal import DEFAULT_ASIS_DISTANCE_M, asis_distance

    w = walk(WalkerParams(rate_hz=30.0, duration_s=5.0))
    m = _markers_of(w)
    pos = np.array(m.position_m)
    jl, jr = m.labels.index("L_HIP"), m.labels.index("R_HIP")
    for j in (jl, jr):  # ASIS markers (as in the test above)
        pos[:, j, 0] += 0.22 * 0.24
        pos[:, j, 2] += 0.30 * 0.24
    full = m.replace(position_m=pos.copy())
    assert abs(asis_distance(full) - 0.24) < 0.02  # measured where both are seen
    pos[:, jl] = np.nan  # the far hip hidden ...
    pos[40, jl] = pos[40, jr] + np.array([0.0, 0.0, 1.19])  # ... but for one label on something else
    few = m.replace(position_m=pos.copy())
    assert asis_distance(few) is None
    pos[40:60, jl] = pos[40:60, jr] + np.array([0.0, 0.0, 0.6])  # 20 frames, but no pelvis is 0.6 m wide
    assert asis_distance(m.replace(position_m=pos)) is None
    rep = GaitAnalysis({"hip_marker": "asis"}).run(CTX, markers=few)["gait"].report
    assert any(f"{DEFAULT_ASIS_DISTANCE_M:.3f} m, typical adult value" in n for n in rep["quality"]["notes"])
    est = np.array([np.nan if x is None else x for x in rep["knee_angle"]["R"]])
    ref = np.interp(rep["knee_angle"]["time_s"], w["time_s"], w["knee_angle_deg"][:, 1])
    ok = np.isfinite(est)
    assert ok.mean() > 0.9 and np.sqrt(np.mean((est[ok] - ref[ok]) ** 2)) < 1.0


def test_configs_refuse_values_that_cannot_work() -> None:
    """A zero rate, a fraction above 1 or a stride window upside down were accepted and gave empty
    or nonsensical reports; validate refuses them with the key."""
    from kinegait.stages.analyze.events_gradient import GradientConfig
    from kinegait.stages.analyze.spatiotemporal import SpatioTemporalConfig
    from pydantic import ValidationError

    for bad in ({"rate_hz": 0}, {"max_filled_fraction": 1.5}, {"cycle_points": 1}, {"min_stride_s": 3.5}):
        with pytest.raises(ValidationError):
            SpatioTemporalConfig(**bad)
    with pytest.raises(ValidationError, match="hs_threshold_ratio"):
        GradientConfig(hs_threshold_ratio=1.2)
    assert SpatioTemporalConfig(min_stride_s=0.4, max_stride_s=2.0).max_stride_s == 2.0


def _vertical_landings(w: dict, side: str = "R", early_s: float = 0.06, lift_m: float = 0.015) -> dict:
    """``w`` with each ``side`` heel's forward travel finished ``early_s`` before its heel strike
    and the heel still ``lift_m`` up then: the last part of the descent is purely vertical."""
    t = w["time_s"]
    j = list(walker_markers(1.0)[0].labels).index(f"{side}_HEE")
    pos = np.array(w["position_m"], copy=True)
    h = pos[:, j, 0].copy()
    for ths in (e["time_s"] for e in w["events"] if e["side"] == side and e["kind"] == "heel_strike"):
        warp = np.clip((t - (ths - 0.36)) / 0.3, 0, 1) * (t < ths + 0.2)  # ends in stance, where h is flat
        pos[:, j, 0] = np.where(warp > 0, np.interp(t + early_s * warp, t, h), pos[:, j, 0])
        pos[:, j, 2] += lift_m * np.clip((t - (ths - 0.3)) / 0.1, 0, 1) * np.clip((ths - t) / early_s, 0, 1)
    return {**w, "position_m": pos}


def _hs_errors_ms(events: list[dict], w: dict, side: str = "R") -> np.ndarray:
    hs = _hs(events, side)
    truth = [e["time_s"] for e in w["events"] if e["side"] == side and e["kind"] == "heel_strike"]
    return np.array([1000 * (min(hs, key=lambda x: abs(x - T)) - T) for T in truth])


def test_gradient_landing_check_moves_an_early_heel_strike_to_contact() -> None:
    """realgait (s25, unfiltered_walking): the heel stops moving forward 1-2 cm above the floor
    and drops vertically, so the forward-speed rule lands 30-90 ms early. With the landing
    check (version 5) the heel strike moves to the heel's arrival at its contact height; with
    it off (the default) the paper's rule is unchanged; the other foot is not affected."""
    fine = walk(WalkerParams(rate_hz=210.0, duration_s=5.0))
    w = _vertical_landings(fine)
    w = {**w, "time_s": w["time_s"][::7], "position_m": w["position_m"][::7]}  # 30 Hz
    w0 = {**fine, "time_s": fine["time_s"][::7], "position_m": fine["position_m"][::7]}
    m = _markers_of(w)
    tr = prepare(m)
    off, on = gradient_events(tr), gradient_events(tr, landing_check=True)
    e_off, e_on = _hs_errors_ms(off, w), _hs_errors_ms(on, w)
    assert e_off.size >= 4 and np.all(e_off < -45)  # the paper's rule fires early here
    assert np.all(np.abs(e_on) < 30) and np.abs(e_on).mean() < 0.5 * np.abs(e_off).mean()
    np.testing.assert_allclose(_hs(off), _hs(gradient_events(prepare(m), landing_check=False)))
    # the left heel and all toe offs are untouched
    rest = lambda ev: [e for e in ev if e["side"] == "L" or e["kind"] == "toe_off"]  # noqa: E731
    assert rest(on) == rest(off) == rest(gradient_events(prepare(_markers_of(w0))))
    # the stage's config reaches it; an ankle standing in for the heel is never checked
    got = GradientEvents({"landing_check": True}).run(CTX, markers=m)["events"].model_dump()["events"]
    np.testing.assert_allclose(_hs(got), _hs(on), atol=1e-6)
    pos = np.array(m.position_m, copy=True)
    pos[:, m.labels.index("R_HEE")] = np.nan
    noheel = prepare(m.replace(position_m=pos))
    assert gradient_events(noheel, landing_check=True) == gradient_events(noheel)


@pytest.mark.parametrize("noise_m", [0.0, 0.004])
def test_gradient_landing_check_leaves_normal_landings_alone(noise_m: float) -> None:
    """A heel that reaches the floor while still moving forward (the walker's landing), also with
    4 mm Kinect-like jitter: the landing check changes no event."""
    w = walk(WalkerParams(rate_hz=30.0, duration_s=6.0, noise_m=noise_m, seed=3))
    tr = prepare(_markers_of(w))
    assert gradient_events(tr, landing_check=True) == gradient_events(tr)
    assert len(_hs(gradient_events(tr))) >= 4
