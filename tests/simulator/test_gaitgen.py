"""Gait generator: determinism, pattern properties, planted feet, truth consistency."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.mocap_io import MODEL_MARKERS
from kinegait.stages.source.simulator.gaitgen import (
    PATTERNS,
    Anthropometry,
    GaitParams,
    generate_gait,
    generate_static,
)


def _side(strides, side, key):
    return np.array([s[key] for s in strides if s["side"] == side and s[key] is not None])


def test_deterministic_per_seed() -> None:
    a = generate_gait(GaitParams(pattern="healthy", n_strides=3), seed=5)
    b = generate_gait(GaitParams(pattern="healthy", n_strides=3), seed=5)
    c = generate_gait(GaitParams(pattern="healthy", n_strides=3), seed=6)
    np.testing.assert_array_equal(a.motion.positions_m, b.motion.positions_m)
    assert a.events == b.events
    assert a.motion.positions_m.shape != c.motion.positions_m.shape or not np.allclose(a.motion.positions_m, c.motion.positions_m)
    assert a.events != c.events


@pytest.mark.parametrize("pattern", PATTERNS)
def test_events_alternate_and_truth_is_consistent(pattern: str) -> None:
    g = generate_gait(GaitParams(pattern=pattern, n_strides=4), seed=1)
    hs = [e for e in g.events if e["kind"] == "heel_strike"]
    assert [e["side"] for e in hs] == ["R", "L"] * (len(hs) // 2) + ["R"] * (len(hs) % 2)
    assert len([s for s in g.strides if s["side"] == "R"]) == 4
    for s in g.strides:
        assert s["duration_s"] == pytest.approx(s["end_s"] - s["start_s"])
        assert s["stance_s"] + s["swing_s"] == pytest.approx(s["duration_s"])
        assert 50 < s["stance_pct"] < 80
    # stride length truth = heel marker displacement between the two heel strikes
    t = g.motion.time_s
    for s in g.strides:
        j = MODEL_MARKERS.index(f"{s['side']}_HEE")
        x0 = np.interp(s["start_s"], t, g.motion.positions_m[:, j, 0])
        x1 = np.interp(s["end_s"], t, g.motion.positions_m[:, j, 0])
        assert s["length_m"] == pytest.approx(x1 - x0, abs=2e-3)
    assert np.isfinite(g.motion.positions_m).all()
    # no marker below the floor, markers move at human speeds (< 12 m/s at 500 Hz: no jumps)
    assert np.nanmin(g.motion.positions_m[..., 2]) > 0.0
    v = np.linalg.norm(np.diff(g.motion.positions_m, axis=0), axis=2) * g.motion.rate_hz
    assert v.max() < 12.0


def test_stance_foot_is_planted() -> None:
    g = generate_gait(GaitParams(pattern="healthy", n_strides=3), seed=2)
    t = g.motion.time_s
    j = MODEL_MARKERS.index("R_HEE")
    for s in [s for s in g.strides if s["side"] == "R"]:
        # foot flat: 25-45 % of stance; the heel marker does not move
        a = s["start_s"] + 0.25 * s["stance_s"]
        b = s["start_s"] + 0.45 * s["stance_s"]
        m = (t >= a) & (t <= b)
        assert np.ptp(g.motion.positions_m[m, j, 0]) < 1e-6
        assert np.ptp(g.motion.positions_m[m, j, 2]) < 1e-6


def test_healthy_variability_and_speed() -> None:
    g = generate_gait(GaitParams(pattern="healthy", n_strides=12), seed=3)
    d = _side(g.strides, "R", "duration_s")
    cv = d.std(ddof=1) / d.mean()
    assert 0.003 < cv < 0.04  # realistic stride-time CV (1-3 %)
    stride = _side(g.strides, "R", "length_m").mean()
    assert stride / d.mean() == pytest.approx(1.30, rel=0.08)
    knee = g.knee_angle_deg
    assert 55 < knee[:, 1].max() < 68 and knee[:, 1].min() < 8


def test_hemiparetic_asymmetry() -> None:
    g = generate_gait(GaitParams(pattern="hemiparetic", affected_side="R", n_strides=5), seed=4)
    st_aff = _side(g.strides, "R", "stance_pct").mean()
    st_una = _side(g.strides, "L", "stance_pct").mean()
    assert st_una - st_aff > 5  # longer stance on the unaffected side
    step_aff = np.mean([s["length_m"] for s in g.steps if s["side"] == "R"])
    step_una = np.mean([s["length_m"] for s in g.steps if s["side"] == "L"])
    assert step_aff / step_una > 1.15  # asymmetric step length
    k = g.knee_angle_deg  # columns L, R
    assert k[:, 0].max() - k[:, 1].max() > 10  # reduced knee flexion on the affected side
    # mirrored when the left side is affected
    h = generate_gait(GaitParams(pattern="hemiparetic", affected_side="L", n_strides=5), seed=4)
    assert h.knee_angle_deg[:, 1].max() - h.knee_angle_deg[:, 0].max() > 10


def test_stiff_knee_and_slow() -> None:
    s = generate_gait(GaitParams(pattern="stiff-knee", affected_side="R", n_strides=3), seed=1)
    assert s.knee_angle_deg[:, 1].max() < 30 and s.knee_angle_deg[:, 0].max() > 50
    # the stiff leg clears the floor by hip hiking: its hip joint centre rises above standing height
    assert s.body.joints["R_hip"][:, 2].max() > s.body.joints["L_hip"][:, 2].max() + 0.01
    slow = generate_gait(GaitParams(pattern="slow", n_strides=3), seed=1)
    healthy = generate_gait(GaitParams(pattern="healthy", n_strides=3), seed=1)
    assert slow.params["speed_m_s"] < 0.7 * healthy.params["speed_m_s"]
    assert np.mean(_side(slow.strides, "L", "stance_pct")) > np.mean(_side(healthy.strides, "L", "stance_pct")) + 3


def test_anthropometry_scales_segments() -> None:
    small = generate_gait(GaitParams(n_strides=2), Anthropometry(height_m=1.55), seed=0)
    tall = generate_gait(GaitParams(n_strides=2), Anthropometry(height_m=1.95), seed=0)
    leg = lambda g: np.linalg.norm(g.body.joints["R_hip"] - g.body.joints["R_knee"], axis=1).mean()  # noqa: E731
    assert leg(tall) / leg(small) == pytest.approx(1.95 / 1.55, rel=1e-3)
    with pytest.raises(ValueError, match="unknown gait pattern"):
        generate_gait(GaitParams(pattern="running"), seed=0)  # type: ignore[arg-type]


def test_static_trial() -> None:
    g = generate_static(Anthropometry(height_m=1.7), duration_s=2.0, seed=1)
    assert g.events == [] and g.strides == []
    p = g.motion.positions_m
    assert np.ptp(p[:, MODEL_MARKERS.index("R_ANK")], axis=0).max() < 1e-9  # feet still
    assert 0.002 < np.ptp(p[:, MODEL_MARKERS.index("R_SHO"), 0]) < 0.03  # postural sway of millimetres
    assert g.knee_angle_deg.max() < 6


def _heel_at_toe_offs(g, side: str | None = None) -> list[tuple[float, float]]:
    """(height above the stance minimum, m; vertical velocity jump across toe off, m/s) per toe off."""
    mo = g.motion
    r = mo.rate_hz
    out = []
    for e in g.events:
        if e["kind"] != "toe_off" or (side is not None and e["side"] != side):
            continue
        z = mo.marker(f"{e['side']}_HEE")[:, 2]
        i = int(np.floor(e["time_s"] * r))
        w = int(0.6 * r)
        if i < w or i + w >= len(z):
            continue
        before = (z[i] - z[i - 2]) * r / 2
        after = (z[i + 3] - z[i + 1]) * r / 2
        out.append((float(z[i] - z[i - w:i + w].min()), float(after - before)))
    return out


def test_toe_rocker_lifts_the_heel_at_toe_off_without_a_velocity_jump() -> None:
    # Real force-plate toe offs (benchmarks/generator_fidelity.py): the heel ~203 mm (IQR 178-215)
    # above its stance minimum; a forefoot rocker alone (simulator 2) left it at 165 mm, and the
    # swing's knee curve restarted the ankle's vertical velocity (jump ~0.6 m/s at toe off).
    for seed in (0, 1):
        rows = _heel_at_toe_offs(generate_gait(GaitParams(pattern="healthy"), Anthropometry(height_m=1.75), seed=seed))
        assert len(rows) >= 4
        for height, jump in rows:
            assert 0.18 <= height <= 0.225
            assert abs(jump) < 0.15


def test_hemiparetic_push_off_reduced() -> None:
    healthy = np.median([h for h, _ in _heel_at_toe_offs(generate_gait(GaitParams(pattern="healthy"), seed=0))])
    g = generate_gait(GaitParams(pattern="hemiparetic", affected_side="R"), seed=0)
    aff = np.median([h for h, _ in _heel_at_toe_offs(g, "R")])
    unaff = np.median([h for h, _ in _heel_at_toe_offs(g, "L")])
    assert aff < unaff < healthy
    assert all(abs(j) < 0.15 for _, j in _heel_at_toe_offs(g))


def _forward_speeds_at_toe_offs(g, side: str | None = None) -> list[tuple[float, float]]:
    """(heel, toe marker) forward velocity at each toe off, m/s (central differences over +-10 ms,
    as benchmarks/generator_fidelity.py)."""
    mo = g.motion
    r = mo.rate_hz
    k = round(0.010 * r)
    out = []
    for e in g.events:
        if e["kind"] != "toe_off" or (side is not None and e["side"] != side):
            continue
        i = round(e["time_s"] * r)
        if i - k < 0 or i + k >= mo.n_frames:
            continue
        v = [float(mo.marker(f"{e['side']}_{m}")[i + k, 0] - mo.marker(f"{e['side']}_{m}")[i - k, 0]) * r / (2 * k)
             for m in ("HEE", "TOE")]
        out.append((v[0], v[1]))
    return out


def test_the_foot_leaves_the_floor_moving_forward() -> None:
    # Real force-plate toe offs (benchmarks/generator_fidelity.py): heel 2.45 m/s (IQR 2.07-2.60),
    # toe marker 1.19 m/s (0.80-1.40); simulator 3 (toe tip planted to toe off): 1.36 / 0.56.
    for seed in (0, 1):
        g = generate_gait(GaitParams(pattern="healthy"), Anthropometry(height_m=1.75), seed=seed)
        rows = _forward_speeds_at_toe_offs(g)
        assert len(rows) >= 4
        for heel, toe in rows:
            assert 2.07 <= heel <= 2.60
            assert 0.80 <= toe <= 1.40
        # The toe roll-off is late pre-swing only: the heel contact stays put in mid stance, and
        # the toe marker hardly moves forward until the last ~10 % of stance.
        tt = g.motion.time_s
        for s in "LR":
            hs = [e["time_s"] for e in g.events if e["side"] == s and e["kind"] == "heel_strike"]
            to = [e["time_s"] for e in g.events if e["side"] == s and e["kind"] == "toe_off"]
            for a in hs:
                later = [v for v in to if v > a]
                if not later:
                    continue
                b = later[0]
                mid = (tt > a + 0.2 * (b - a)) & (tt < a + 0.5 * (b - a))
                assert np.ptp(g.body.joints[f"{s}_heel"][mid, 0]) < 1e-9
                late = (tt > a + 0.6 * (b - a)) & (tt < a + 0.9 * (b - a))
                assert np.ptp(g.motion.marker(f"{s}_TOE")[late, 0]) < 0.02


def test_hemiparetic_affected_foot_leaves_the_floor_slower() -> None:
    healthy = np.median([t for _, t in _forward_speeds_at_toe_offs(generate_gait(GaitParams(pattern="healthy"), seed=0))])
    g = generate_gait(GaitParams(pattern="hemiparetic", affected_side="L"), seed=0)
    aff = np.median([t for _, t in _forward_speeds_at_toe_offs(g, "L")])
    unaff = np.median([t for _, t in _forward_speeds_at_toe_offs(g, "R")])
    assert 0.0 < aff < unaff < healthy
