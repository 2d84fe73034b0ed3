"""Out-of-sample check of the gradient method's calibrated thresholds (issue 5).

The defaults of ``events-gradient`` (hs_threshold_ratio 0.11, to_threshold_ratio 0.28) were
chosen on all realgait trials at 30 Hz. Here the thresholds are re-fitted (zero mean bias) on
one half of the labs and tested on the other: c3d.org + ktk versus OpenCap + OpenSim, both ways.
The landing threshold used when the ankle stands in for a missing heel marker
(hs_ankle_threshold_ratio, events-gradient version 3) is checked leave-one-subject-out on the
trials without heel markers (c3d.org samples 03 and 11; sample 03's two files are one group,
they may be the same subject): fitted on the other subjects, tested on the held-out one.
The heel-strike landing check (events-gradient version 5, ``landing_check``) is validated
leave-one-subject-out on every real trial: its height limit and tolerance (LANDING_GRID) are
chosen on the other subjects (lowest heel-strike MAE), tested on the held-out one, and the
pooled held-out heel strikes, toe offs and stance / swing durations are compared with the check
off. Its smoothing and jitter factors are not fitted here (they guard against camera noise and
were set on generated gait, seed 11); the generated-truth part (seed 0, 2 mm noise like
benchmarks/accuracy.py's walker, and 4 mm) checks that noise does not set it off.
Prints and writes benchmarks/results/event_calibration.json.
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
from kinegait.stages.analyze.events_gradient import HS_ANKLE_THRESHOLD_RATIO, gradient_events
from kinegait.stages.common.gait_metrics import strides_from_events
from kinegait.stages.common.gaitprep import SagittalTrial, prepare
from kinegait.stages.fill.bezier import BezierFill

from kinegait.stage import StageContext
from kinegait.trial import TrialInfo

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import accuracy as A  # noqa: E402

GRID = np.round(np.arange(0.06, 0.40, 0.02), 2)
#: Landing check constants tried (landing_height_mm, landing_tolerance_mm).
LANDING_GRID = [(h, t) for h in (3.0, 5.0, 8.0, 12.0) for t in (1.0, 2.0, 3.0, 4.0)]


def subject_of(p: Path) -> str:
    """Subject key of a realgait file: lab folder + the stem's first word (s25, subject4, rajagopal...)."""
    return f"{p.parent.name}/{p.stem.split('_')[0]}"


def check_errors(items: list[tuple[SagittalTrial, list[dict]]], landing: dict | None) -> dict[str, np.ndarray]:
    """Heel strike / toe off errors (ms) and stance / swing duration errors (% of truth) of matched
    strides, events-gradient defaults plus the landing check ``landing`` (None: check off)."""
    kw = {} if landing is None else {"landing_check": True, **landing}
    out: dict[str, list[float]] = {"hs": [], "to": [], "stance": [], "swing": [], "n_det": [], "n_truth": []}
    for tr, ev in items:
        det = gradient_events(tr, **kw)
        for truth, d in A.match_events(det, ev):
            if d is not None:
                out["hs" if truth["kind"] == "heel_strike" else "to"].append(1000 * (d["time_s"] - truth["time_s"]))
        est = strides_from_events(det)
        for ts in strides_from_events(ev):
            e = A.nearest(est, ts["start_s"], ts["side"])
            if e is not None:
                out["stance"].append(100 * (e["stance_s"] - ts["stance_s"]) / ts["stance_s"])
                out["swing"].append(100 * (e["swing_s"] - ts["swing_s"]) / ts["swing_s"])
        out["n_det"].append(len(det))
        out["n_truth"].append(len(ev))
    return {k: np.asarray(v, float) for k, v in out.items()}


def summary(e: dict[str, np.ndarray], complete_truth: bool = False) -> dict[str, float | int]:
    """MAE / bias / worst of the events (ms), mean and SD of the stance / swing errors (%), and
    the detections; event F1 only with ``complete_truth`` (force plates see only some contacts)."""
    r: dict[str, float | int] = {"n_hs": int(e["hs"].size), "n_to": int(e["to"].size), "n_strides": int(e["stance"].size)}
    for k in ("hs", "to"):
        r.update({f"{k}_mae_ms": float(np.abs(e[k]).mean()), f"{k}_bias_ms": float(e[k].mean()),
                  f"{k}_worst_ms": float(np.abs(e[k]).max())})
    for k in ("stance", "swing"):
        r.update({f"{k}_pct_mean": float(e[k].mean()), f"{k}_pct_sd": float(e[k].std(ddof=1))})
    n_m, n_d, n_t = e["hs"].size + e["to"].size, int(e["n_det"].sum()), int(e["n_truth"].sum())
    r.update({"n_detected": n_d, "n_truth": n_t, "n_matched": int(n_m)})
    if complete_truth:
        prec, rec = n_m / n_d, n_m / n_t
        r["event_f1_pct"] = float(200 * prec * rec / (prec + rec))
    return r


def fmt(r: dict) -> str:
    return (f"HS MAE {r['hs_mae_ms']:.1f} ms (bias {r['hs_bias_ms']:+.1f}, worst {r['hs_worst_ms']:.0f}, n {r['n_hs']}), "
            f"TO MAE {r['to_mae_ms']:.1f} (bias {r['to_bias_ms']:+.1f}), stance {r['stance_pct_mean']:+.2f} "
            f"({r['stance_pct_sd']:.2f}) %, swing {r['swing_pct_mean']:+.2f} ({r['swing_pct_sd']:.2f}) % "
            f"[{r['n_strides']} strides]" + (f", F1 {r['event_f1_pct']:.2f} %" if "event_f1_pct" in r else ""))


def walker_items(noise_m: float, hemiparetic: bool, n_subjects: int = 5, n_trials: int = 8, seed: int = 0
                 ) -> list[tuple[SagittalTrial, list[dict]]]:
    """benchmarks/accuracy.py's walker cohort (the same draws as its walker_trials for the same
    seed) with ``noise_m`` marker noise, prepared for the detector."""
    return [(prepare(A.walker_markers_of(t["walk"])), t["walk"]["events"])
            for t in A.walker_trials(n_subjects, n_trials, hemiparetic, seed, noise_m=noise_m)]


def errors(items: list, hs: float, to: float, hs_ankle: float | None = HS_ANKLE_THRESHOLD_RATIO
           ) -> tuple[np.ndarray, np.ndarray]:
    h, t = [], []
    for tr, ev in items:
        for truth, d in A.match_events(gradient_events(tr, hs, to, hs_ankle_threshold_ratio=hs_ankle), ev):
            if d is not None:
                (h if truth["kind"] == "heel_strike" else t).append(1000 * (d["time_s"] - truth["time_s"]))
    return np.array(h), np.array(t)


def landing_check_loso(subjects: dict[str, list]) -> dict[str, dict]:
    """The landing check leave-one-subject-out on the real trials, then on generated truth (module doc)."""
    cache = {(k, c): check_errors(v, None if c is None else {"landing_height_mm": c[0], "landing_tolerance_mm": c[1]})
             for k, v in subjects.items() for c in [None, *LANDING_GRID]}

    def cat(es: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        return {f: np.concatenate([e[f] for e in es]) for f in es[0]}

    def pooled(keys: list[str], c: tuple[float, float] | None) -> dict[str, np.ndarray]:
        return cat([cache[(k, c)] for k in keys])

    per: dict[str, dict] = {}
    held_on, held_off = [], []
    for held in sorted(subjects):
        train = [k for k in subjects if k != held]
        fit = min(LANDING_GRID, key=lambda c: float(np.abs(pooled(train, c)["hs"]).mean()))
        on, off = cache[(held, fit)], cache[(held, None)]
        held_on.append(on)
        held_off.append(off)
        per[held] = {"fitted": {"landing_height_mm": fit[0], "landing_tolerance_mm": fit[1]},
                     "n_hs": int(on["hs"].size),
                     "hs_mae_ms": float(np.abs(on["hs"]).mean()) if on["hs"].size else None,
                     "hs_bias_ms": float(on["hs"].mean()) if on["hs"].size else None,
                     "off_hs_mae_ms": float(np.abs(off["hs"]).mean()) if off["hs"].size else None,
                     "off_hs_bias_ms": float(off["hs"].mean()) if off["hs"].size else None}
        if on["hs"].size:
            print(f"landing check, fit without {held} (height {fit[0]:g} mm, tolerance {fit[1]:g} mm) -> {held}: "
                  f"HS MAE {per[held]['hs_mae_ms']:.1f} ms (bias {per[held]['hs_bias_ms']:+.1f}), check off "
                  f"{per[held]['off_hs_mae_ms']:.1f} (bias {per[held]['off_hs_bias_ms']:+.1f}), n {on['hs'].size}")
    res = {"landing_check_loso": {"per_subject": per, "held_out_check_on": summary(cat(held_on)),
                                  "check_off": summary(cat(held_off))}}
    print("landing check LOSO, pooled held-out, check on:  " + fmt(res["landing_check_loso"]["held_out_check_on"]))
    print("landing check LOSO, pooled held-out, check off: " + fmt(res["landing_check_loso"]["check_off"]))
    gen = {}
    for noise in (0.002, 0.004):
        for hemi in (False, True):
            items = walker_items(noise, hemi)
            key = f"walker_{'hemiparetic' if hemi else 'healthy'}_noise_{1000 * noise:g}mm"
            gen[key] = {"check_on": summary(check_errors(items, {}), True),
                        "check_off": summary(check_errors(items, None), True)}
            for k in ("check_on", "check_off"):
                print(f"landing check (defaults), {key}, {k}: {fmt(gen[key][k])}")
    res["landing_check_generated"] = gen
    return res


def main() -> int:
    warnings.simplefilter("ignore", RuntimeWarning)
    groups: dict[str, list] = {"c3dorg+ktk": [], "opencap+opensim": []}
    ankle: dict[str, list] = {}  # subject -> trials whose heel strikes come from the ankle marker
    subjects: dict[str, list] = {}  # subject -> all its trials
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
            subjects.setdefault(subject_of(p), []).append((tr, ev))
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
    out.update(landing_check_loso(subjects))
    dest = REPO / "benchmarks" / "results" / "event_calibration.json"
    dest.write_text(json.dumps(out, indent=1))
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
