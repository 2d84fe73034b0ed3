"""Out-of-sample check of the gradient method's calibrated thresholds (issue 5).

The defaults of ``events-gradient`` (hs_threshold_ratio 0.11, to_threshold_ratio 0.28) were
chosen on all realgait trials at 30 Hz. Here the thresholds are re-fitted (zero mean bias) on
one half of the labs and tested on the other: c3d.org + ktk versus OpenCap + OpenSim, both ways.
Prints and writes benchmarks/results/event_calibration.json.
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
from kinegait.stages.analyze.events_gradient import gradient_events
from kinegait.stages.common.gaitprep import prepare
from kinegait.stages.fill.bezier import BezierFill

from kinegait.stage import StageContext
from kinegait.trial import TrialInfo

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import accuracy as A  # noqa: E402

GRID = np.round(np.arange(0.06, 0.40, 0.02), 2)


def errors(items: list, hs: float, to: float) -> tuple[np.ndarray, np.ndarray]:
    h, t = [], []
    for tr, ev in items:
        for truth, d in A.match_events(gradient_events(tr, hs, to), ev):
            if d is not None:
                (h if truth["kind"] == "heel_strike" else t).append(1000 * (d["time_s"] - truth["time_s"]))
    return np.array(h), np.array(t)


def main() -> int:
    warnings.simplefilter("ignore", RuntimeWarning)
    groups: dict[str, list] = {"c3dorg+ktk": [], "opencap+opensim": []}
    for p in A.realgait_trials():
        try:
            m, ev, _native, _knee = A.load_realgait(p, 30.0)
        except Exception as exc:  # reported, not hidden
            print(f"skip {p.stem}: {exc}", file=sys.stderr)
            continue
        if ev:
            m = BezierFill().fill(StageContext(trial=TrialInfo(trial_id=p.stem)), m)
            groups["c3dorg+ktk" if p.parent.name in ("c3dorg", "ktk") else "opencap+opensim"].append((prepare(m), ev))
    out = {}
    for train, test in (("c3dorg+ktk", "opencap+opensim"), ("opencap+opensim", "c3dorg+ktk")):
        hs = float(min(GRID, key=lambda r: abs(errors(groups[train], r, 0.28)[0].mean())))
        to = float(min(GRID, key=lambda r: abs(errors(groups[train], 0.11, r)[1].mean())))
        h, t = errors(groups[test], hs, to)
        h0, t0 = errors(groups[test], 0.11, 0.28)
        out[f"train_{train}_test_{test}"] = {
            "fitted": {"hs_threshold_ratio": hs, "to_threshold_ratio": to},
            "test_hs_mae_ms": float(np.abs(h).mean()), "test_hs_bias_ms": float(h.mean()),
            "test_to_mae_ms": float(np.abs(t).mean()), "test_to_bias_ms": float(t.mean()), "n_hs": int(h.size),
            "n_to": int(t.size), "defaults_hs_mae_ms": float(np.abs(h0).mean()), "defaults_to_mae_ms": float(np.abs(t0).mean())}
        r = out[f"train_{train}_test_{test}"]
        print(f"fit on {train} (hs {hs:.2f}, to {to:.2f}) -> {test}: HS MAE {r['test_hs_mae_ms']:.1f} ms "
              f"(bias {r['test_hs_bias_ms']:.1f}), TO MAE {r['test_to_mae_ms']:.1f} ms (bias {r['test_to_bias_ms']:.1f}); "
              f"shipped defaults: HS {r['defaults_hs_mae_ms']:.1f}, TO {r['defaults_to_mae_ms']:.1f} ms")
    dest = REPO / "benchmarks" / "results" / "event_calibration.json"
    dest.write_text(json.dumps(out, indent=1))
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
