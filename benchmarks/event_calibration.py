"""Out-of-sample check of the gradient method's calibrated thresholds (issue 5).

The defaults of ``events-gradient`` (hs_threshold_ratio 0.11, to_threshold_ratio 0.28) were
chosen on all realgait trials at 30 Hz. Here the thresholds are re-fitted (zero mean bias) on
one half of the labs and tested on the other: c3d.org + ktk versus OpenCap + OpenSim, both ways.
The landing threshold used when the ankle stands in for a missing heel marker
(hs_ankle_threshold_ratio, events-gradient version 3) is checked leave-one-subject-out on the
trials without heel markers (c3d.org samples 03 and 11; sample 03's two files are one group,
they may be the same subject): fitted on the other subjects, tested on the held-out one.
Prints and writes benchmarks/results/event_calibration.json.
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
from kinegait.stages.analyze.events_gradient import HS_ANKLE_THRESHOLD_RATIO, gradient_events
from kinegait.stages.common.gaitprep import prepare
from kinegait.stages.fill.bezier import BezierFill

from kinegait.stage import StageContext
from kinegait.trial import TrialInfo

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import accuracy as A  # noqa: E402

GRID = np.round(np.arange(0.06, 0.40, 0.02), 2)


def errors(items: list, hs: float, to: float, hs_ankle: float | None = HS_ANKLE_THRESHOLD_RATIO
           ) -> tuple[np.ndarray, np.ndarray]:
    h, t = [], []
    for tr, ev in items:
        for truth, d in A.match_events(gradient_events(tr, hs, to, hs_ankle_threshold_ratio=hs_ankle), ev):
            if d is not None:
                (h if truth["kind"] == "heel_strike" else t).append(1000 * (d["time_s"] - truth["time_s"]))
    return np.array(h), np.array(t)


def main() -> int:
    warnings.simplefilter("ignore", RuntimeWarning)
    groups: dict[str, list] = {"c3dorg+ktk": [], "opencap+opensim": []}
    ankle: dict[str, list] = {}  # subject -> trials whose heel strikes come from the ankle marker
    for p in A.realgait_trials():
        try:
            m, ev, _native, _knee = A.load_realgait(p, 30.0)
        except Exception as exc:  # reported, not hidden
            print(f"skip {p.stem}: {exc}", file=sys.stderr)
            continue
        if ev:
            m = BezierFill().fill(StageContext(trial=TrialInfo(trial_id=p.stem)), m)
            tr = prepare(m)
            groups["c3dorg+ktk" if p.parent.name in ("c3dorg", "ktk") else "opencap+opensim"].append((tr, ev))
            if all(tr.first_available(s, ("HEE", "ANK"))[0] == f"{s}_ANK" for s in "LR"):
                ankle.setdefault(p.stem.split("_")[0], []).append((tr, ev))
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
    for held in sorted(ankle):
        train = [x for k, v in ankle.items() if k != held for x in v]
        fit = float(min(GRID, key=lambda r: abs(errors(train, 0.11, 0.28, r)[0].mean())))
        h = errors(ankle[held], 0.11, 0.28, fit)[0]
        h_shared = errors(ankle[held], 0.11, 0.28, None)[0]
        h_ship = errors(ankle[held], 0.11, 0.28)[0]
        r = out[f"ankle_fit_without_{held}_test_{held}"] = {
            "fitted": {"hs_ankle_threshold_ratio": fit}, "test_hs_mae_ms": float(np.abs(h).mean()),
            "test_hs_bias_ms": float(h.mean()), "n_hs": int(h.size),
            "shared_threshold_hs_mae_ms": float(np.abs(h_shared).mean()),
            "shared_threshold_hs_bias_ms": float(h_shared.mean()),
            "shipped_hs_mae_ms": float(np.abs(h_ship).mean()), "shipped_hs_bias_ms": float(h_ship.mean())}
        print(f"ankle as heel, fit without {held} (hs_ankle {fit:.2f}) -> {held}: HS MAE {r['test_hs_mae_ms']:.1f} ms "
              f"(bias {r['test_hs_bias_ms']:.1f}, n {h.size}); heel threshold 0.11: {r['shared_threshold_hs_mae_ms']:.1f} "
              f"(bias {r['shared_threshold_hs_bias_ms']:.1f}); shipped {HS_ANKLE_THRESHOLD_RATIO}: "
              f"{r['shipped_hs_mae_ms']:.1f} (bias {r['shipped_hs_bias_ms']:.1f})")
    dest = REPO / "benchmarks" / "results" / "event_calibration.json"
    dest.write_text(json.dumps(out, indent=1))
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
