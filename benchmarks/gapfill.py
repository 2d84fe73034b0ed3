"""Gap-filling accuracy: synthetic gaps in complete trajectories (issue 5, fill).

For each fill plugin, gaps of 3, 6 and 15 frames at 30 Hz (0.1, 0.2, 0.5 s) are cut, one at a
time, into the knee, ankle and heel markers of generated gait (stages/common/walker.py) and of
real trials (realgait, resampled to 30 Hz) wherever the marker is seen around the gap. Reports
the position RMSE (mm), the share of gaps filled, and the knee-angle error the filling induces
(deg). Prints, writes benchmarks/results/gapfill.json.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from kinegait.stages.common.sagittal import knee_angle_deg
from kinegait.stages.common.walker import walker_markers
from kinegait.stages.fill.bezier import BezierFill
from kinegait.stages.fill.cubic_spline import CubicSplineFill
from kinegait.stages.fill.linear import LinearFill
from kinegait.stages.fill.rigid_segment import RigidSegmentFill

from kinegait.artifacts import Markers
from kinegait.stage import StageContext
from kinegait.trial import TrialInfo

REPO = Path(__file__).resolve().parents[1]
CTX = StageContext(trial=TrialInfo(trial_id="gapfill"))
GAPS = (3, 6, 15)
MARKERS = ("R_KNE", "R_ANK", "R_HEE")


def fills() -> list:
    # the same max gap for all, so that every method is asked to fill every gap
    return [BezierFill({"max_gap_s": 0.6}), CubicSplineFill({"max_gap_s": 0.6}), LinearFill({"max_gap_s": 0.6}),
            RigidSegmentFill({"max_gap_s": 0.6, "fallback_max_gap_s": 0.6})]


def knee_r(m: Markers, pos: np.ndarray) -> np.ndarray:
    i = [m.labels.index(n) for n in ("R_HIP", "R_KNE", "R_ANK")]
    return knee_angle_deg(pos[:, i[0]], pos[:, i[1]], pos[:, i[2]], m.vertical_axis, m.progression_axis)


def sweep(m: Markers, stride: int = 4) -> dict[str, dict[str, dict[str, float]]]:
    out: dict[str, dict[str, dict[str, float]]] = {}
    truth = np.asarray(m.position_m)
    k_true = knee_r(m, truth)
    legs = [m.labels.index(f"R_{n}") for n in ("HIP", "KNE", "ANK", "HEE", "TOE")]
    for f in fills():
        res: dict[str, dict[str, float]] = {}
        for g in GAPS:
            err, kerr, n, ok = [], [], 0, 0
            for name in MARKERS:
                j = m.labels.index(name)
                for a in range(6, truth.shape[0] - g - 6, stride):
                    if not np.isfinite(truth[a - 3:a + g + 3, legs]).all():
                        continue  # the right leg seen around the gap: a clean reference
                    pos = truth.copy()
                    pos[a:a + g, j] = np.nan
                    got = np.asarray(f.fill(CTX, m.replace(position_m=pos)).position_m)
                    n += 1
                    if not np.isfinite(got[a:a + g, j]).all():
                        continue
                    ok += 1
                    err.append(np.sqrt(np.mean(np.sum((got[a:a + g, j] - truth[a:a + g, j]) ** 2, -1))) * 1000)
                    if name in ("R_KNE", "R_ANK"):
                        kerr.append(float(np.max(np.abs(knee_r(m, got)[a:a + g] - k_true[a:a + g]))))
            res[f"{g}_frames"] = {"rmse_mm": float(np.mean(err)) if err else None, "filled_pct": 100 * ok / max(n, 1),
                                  "knee_max_err_deg": float(np.mean(kerr)) if kerr else None, "gaps": n}
        out[f.name] = res
    return out


def main() -> int:
    warnings.simplefilter("ignore", RuntimeWarning)
    t0 = time.perf_counter()
    results: dict[str, object] = {"walker_30hz": sweep(walker_markers(6.0, rate_hz=30.0, noise_m=0.001)[0])}
    shared = REPO.parent / "shared" / "data" / "realgait"
    if shared.is_dir():
        sys.path.insert(0, str(REPO / "benchmarks"))
        from accuracy import load_realgait

        real = {}
        for p in ("opencap/subject4_walkingTS1.npz", "opensim/rajagopal_motion_capture_walk.npz",
                  "c3dorg/s26_Capture0002.npz"):
            m, *_ = load_realgait(shared / p, 30.0)
            real[Path(p).stem] = sweep(m)
        results["realgait_30hz"] = real
    results["seconds"] = time.perf_counter() - t0
    def show(name: str, r: dict) -> None:
        print(f"== {name}")
        for method, per in r.items():
            print(f"  {method:13s} " + "  ".join(
                f"{g}: {v['rmse_mm']:.1f} mm, knee {v['knee_max_err_deg'] or 0:.2f} deg, {v['filled_pct']:.0f} % filled"
                if v["rmse_mm"] is not None else f"{g}: n/a" for g, v in per.items()))
    show("walker 30 Hz", results["walker_30hz"])  # type: ignore[arg-type]
    for k, v in results.get("realgait_30hz", {}).items():  # type: ignore[union-attr]
        show(f"{k} (30 Hz)", v)
    out = REPO / "benchmarks" / "results" / "gapfill.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    print(f"wrote {out} in {results['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
