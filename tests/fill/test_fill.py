"""Gap filling: accuracy on synthetic gaps, flags, reported gaps, real time gaps, contracts."""

from __future__ import annotations

import numpy as np
import pytest
from kinegait.stages.common.gaps import find_gaps
from kinegait.stages.common.walker import walker_markers
from kinegait.stages.fill.bezier import BezierFill
from kinegait.stages.fill.cubic_spline import CubicSplineFill
from kinegait.stages.fill.linear import LinearFill
from kinegait.stages.fill.rigid_segment import RigidSegmentFill

from kinegait.artifacts import Markers
from kinegait.stage import StageContext
from kinegait.testing import StageContractTests
from kinegait.trial import TrialInfo

CTX = StageContext(trial=TrialInfo(trial_id="t"))


def _markers(rate_hz: float = 30.0) -> Markers:
    return walker_markers(4.0, rate_hz=rate_hz)[0]


def _with_gap(m: Markers, name: str, start: int, length: int) -> Markers:
    pos = np.array(m.position_m, copy=True)
    pos[start:start + length, m.labels.index(name)] = np.nan
    return m.replace(position_m=pos)


def _rmse_mm(filled: Markers, truth: Markers, name: str, start: int, length: int) -> float:
    j = truth.labels.index(name)
    d = filled.position_m[start:start + length, j] - truth.position_m[start:start + length, j]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=-1))) * 1000)


def _sweep_rmse_mm(fill, truth: Markers, name: str, length: int) -> float:
    """Mean RMSE over gaps of ``length`` frames placed every 3 frames through the trial."""
    out = []
    for start in range(10, truth.time_s.size - 10 - length, 3):
        out.append(_rmse_mm(fill.fill(CTX, _with_gap(truth, name, start, length)), truth, name, start, length))
    return float(np.mean(out))


@pytest.mark.parametrize(("length", "bound_mm"), [(3, 7.0), (6, 18.0)])
def test_bezier_accuracy_short_gaps(length: int, bound_mm: float) -> None:
    """30 Hz walker (abrupt heel landings make it harder than real gait, see benchmarks/gapfill.py)."""
    truth = _markers()
    for name in ("R_KNE", "R_HEE"):
        e_bez = _sweep_rmse_mm(BezierFill(), truth, name, length)
        assert e_bez < bound_mm
        assert e_bez < 0.5 * _sweep_rmse_mm(LinearFill(), truth, name, length)


def test_bezier_accuracy_real_trial(realgait_dir, tmp_path) -> None:
    from kinegait.stages.source.mocap import MocapSource

    from kinegait.store import TrialStore

    src = MocapSource({"target_rate_hz": 30.0})
    info = TrialInfo(trial_id="ts1")
    with TrialStore.create(tmp_path / "t.zarr", info) as st:
        src.materialize(StageContext(trial=info), str(realgait_dir / "opencap" / "subject4_walkingTS1.npz"), st)
    truth = src.load(TrialStore.open(tmp_path / "t.zarr"))["markers"]
    assert _sweep_rmse_mm(BezierFill(), truth, "R_KNE", 3) < 2.0
    assert _sweep_rmse_mm(BezierFill(), truth, "R_KNE", 6) < 6.0


def test_filled_flags_and_untouched_samples() -> None:
    truth = _markers()
    holed = _with_gap(truth, "R_KNE", 30, 4)
    got = BezierFill().fill(CTX, holed)
    j = truth.labels.index("R_KNE")
    assert got.filled[30:34, j].all()
    assert got.filled.sum() == 4
    ok = np.isfinite(holed.position_m)
    np.testing.assert_array_equal(got.position_m[ok], holed.position_m[ok])
    assert np.isnan(holed.position_m[30:34, j]).all()  # the input is unchanged


def test_long_gap_stays_and_is_reported() -> None:
    truth = _markers()
    got = BezierFill({"max_gap_s": 0.3}).fill(CTX, _with_gap(truth, "R_ANK", 20, 12))  # 13 periods = 0.43 s
    j = truth.labels.index("R_ANK")
    assert np.isnan(got.position_m[20:32, j]).all()
    assert not got.filled[:, j].any()
    (gap,) = [g for g in got.gaps if g["marker"] == "R_ANK"]
    assert "max_gap_s" in gap["reason"]
    assert gap["start_s"] == pytest.approx(truth.time_s[20])
    assert gap["end_s"] == pytest.approx(truth.time_s[31])


def test_edge_gap_not_filled() -> None:
    truth = _markers()
    got = LinearFill().fill(CTX, _with_gap(truth, "L_TOE", 0, 3))
    j = truth.labels.index("L_TOE")
    assert np.isnan(got.position_m[:3, j]).all()
    assert any(g["marker"] == "L_TOE" and "start or end" in g["reason"] for g in got.gaps)


def test_gap_length_uses_real_timestamps() -> None:
    """Two missing samples around dropped frames: the time span, not the index count, decides."""
    m = _markers()
    keep = np.ones(m.time_s.size, bool)
    keep[41:49] = False  # 8 dropped frames (0.27 s)
    pos = np.array(m.position_m)[keep]
    t = np.asarray(m.time_s)[keep]
    n = t.size
    dropped = Markers(labels=m.labels, time_s=t, position_m=pos, centroid_px=np.full((n, 14, 2), np.nan, np.float32),
                      confidence=np.ones((n, 14), np.float32), filled=np.zeros((n, 14), bool),
                      valid=np.ones(n, bool), frame="lab", vertical_axis="+Z", progression_axis="+X")
    holed = _with_gap(dropped, "R_KNE", 40, 2)  # samples 40, 41 -> span t[42]-t[39] = 0.37 s
    gaps = [g for g in find_gaps(holed.time_s, holed.position_m) if g.marker == m.labels.index("R_KNE")]
    assert gaps[0].duration_s == pytest.approx(t[42] - t[39])
    got = BezierFill({"max_gap_s": 0.3}).fill(CTX, holed)
    assert np.isnan(got.position_m[40:42, m.labels.index("R_KNE")]).all()
    got = BezierFill({"max_gap_s": 0.4}).fill(CTX, holed)
    assert np.isfinite(got.position_m[40:42, m.labels.index("R_KNE")]).all()


def test_linear_exact_on_linear_motion() -> None:
    m = _markers()
    pos = np.array(m.position_m)
    pos[:, 1] = np.stack([m.time_s * 1.2, np.zeros_like(m.time_s), 0.9 + 0 * m.time_s], -1)[:, None, :][:, 0]
    lin = m.replace(position_m=pos)
    got = LinearFill().fill(CTX, _with_gap(lin, "R_HIP", 50, 5))
    np.testing.assert_allclose(got.position_m[50:55, 1], pos[50:55, 1], atol=1e-12)


def test_spline_beats_linear_on_curved_motion() -> None:
    truth = _markers()
    holed = _with_gap(truth, "R_KNE", 40, 6)
    e_lin = _rmse_mm(LinearFill().fill(CTX, holed), truth, "R_KNE", 40, 6)
    e_spl = _rmse_mm(CubicSplineFill().fill(CTX, holed), truth, "R_KNE", 40, 6)
    assert e_spl < e_lin


def test_rigid_segment_rebuilds_long_foot_gap() -> None:
    truth = _markers()
    holed = _with_gap(truth, "R_HEE", 30, 20)  # 0.7 s: beyond Bezier's 0.3 s
    assert np.isnan(BezierFill().fill(CTX, holed).position_m[30:50, 5]).all()
    got = RigidSegmentFill().fill(CTX, holed)
    assert got.filled[30:50, 5].all()
    assert _rmse_mm(got, truth, "R_HEE", 30, 20) < 2.0  # the walker's foot is rigid


def test_rigid_segment_falls_back_to_bezier() -> None:
    truth = _markers()
    # frames 45-49: right mid-stance (not the toe off, where the heel accelerates to ~2.4 m/s as real heels do)
    holed = _with_gap(_with_gap(truth, "R_HEE", 45, 4), "R_TOE", 45, 4)  # foot partner missing too
    got = RigidSegmentFill().fill(CTX, holed)
    assert got.filled[45:49, 5].all() and got.filled[45:49, 6].all()
    assert _rmse_mm(got, truth, "R_HEE", 45, 4) < 10.0


class TestBezierContract(StageContractTests):
    stage_class = BezierFill


class TestLinearContract(StageContractTests):
    stage_class = LinearFill


class TestSplineContract(StageContractTests):
    stage_class = CubicSplineFill


class TestRigidContract(StageContractTests):
    stage_class = RigidSegmentFill


@pytest.mark.parametrize("plugin", [BezierFill, LinearFill, CubicSplineFill, RigidSegmentFill])
def test_min_confidence_refills_doubted_samples(plugin) -> None:
    """A wrongly labelled sample (another marker's position, low confidence) is replaced by the
    filled curve when min_confidence is above its confidence, and flagged; kept at the default."""
    truth = _markers()
    j, k = truth.labels.index("R_HEE"), 40
    pos = np.array(truth.position_m, copy=True)
    pos[k, j] = pos[k, truth.labels.index("L_ANK")]  # a swap for one frame
    conf = np.ones_like(truth.confidence)
    conf[k, j] = 0.37
    bad = truth.replace(position_m=pos, confidence=conf)
    kept = plugin().fill(CTX, bad)
    assert np.array_equal(kept.position_m[k, j], pos[k, j]) and not kept.filled[k, j]
    out = plugin(plugin.Config(min_confidence=0.5)).fill(CTX, bad)
    assert out.filled[k, j] and out.filled.sum() == 1
    assert np.linalg.norm(out.position_m[k, j] - truth.position_m[k, j]) < 0.01
    assert np.array_equal(bad.position_m[k, j], pos[k, j])  # input untouched
