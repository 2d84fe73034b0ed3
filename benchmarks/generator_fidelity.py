"""Foot kinematics at gait events: real force-plate trials versus the gait generator.

Measures, at each event, the heel marker's height above its stance minimum (mm) and its vertical
velocity (mm/s), at heel strike and at toe off, and at toe off the heel's forward velocity and the
toe marker's (the model's L_TOE/R_TOE, usually a metatarsal head) height, vertical and forward
velocity (the gradient event detector finds toe off where the toe's forward velocity rises through
a fraction of its swing peak). Reports median and
interquartile range per group:

* ``real``: every trial in ../shared/data/realgait/*/*.npz with force-plate events (``fp_events``),
  markers mapped to the model's names by the shipped marker maps (mocap_io.map_to_model), vertical and
  progression axes from the file's metadata. Skipped with a message when /work/shared is absent.
* ``generated``: stages/source/simulator/gaitgen.py walks (healthy and hemiparetic, 1.75 m subject,
  seeds 0..N-1), at the generator's exact truth events; hemiparetic also per affected / unaffected side.

The stance minimum is the lowest heel (toe) height within +-0.6 s of the event (one stance of
normal and slow gait); velocities are central differences over +-10 ms at the native rate.
The detector (stages/analyze/events_gradient.py) is calibrated on the real trials, so generated
feet that leave the floor more slowly than real ones make its toe off late on generated gait:
``events_gradient_30hz`` gives its timing error (detected - truth, ms; mean, MAE) on the generated
walks of every pattern (seeds 0..N-1), their markers linearly resampled to 30 Hz without noise.

Usage: ``python benchmarks/generator_fidelity.py [--seeds 4] [--out benchmarks/results/generator_fidelity.json]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from kinegait.stages.analyze.events_gradient import gradient_events
from kinegait.stages.common.gait_metrics import match_events
from kinegait.stages.common.gaitprep import prepare
from kinegait.stages.common.mocap_io import Motion, load_motion, map_to_model
from kinegait.stages.source.mocap import downsample
from kinegait.stages.source.simulator.gaitgen import PATTERNS, GaitParams, generate_gait

from kinegait.artifacts import Markers

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data" / "realgait"
#: Trials that are no straight overground pass (see benchmarks/accuracy.py).
SKIP = {"walkingOptiTrack"}
STANCE_WINDOW_S = 0.6
DIFF_S = 0.010


def _axis(motion: Motion, axis: str) -> tuple[int, float]:
    return "XYZ".index(axis[1]), (1.0 if axis[0] == "+" else -1.0)


def event_rows(motion: Motion, events: list[dict[str, Any]], trial: str,
               role: dict[str, str] | None = None) -> list[dict[str, Any]]:
    """One row per event whose foot markers are present around it: heel (and toe) height above the
    stance minimum, mm, vertical velocity, mm/s, and the toe's forward velocity, mm/s."""
    up, su = _axis(motion, motion.vertical_axis)
    fw, sf = _axis(motion, motion.progression_axis)
    rate = motion.rate_hz
    w = round(STANCE_WINDOW_S * rate)
    k = max(1, round(DIFF_S * rate))
    rows = []
    for e in events:
        side, kind = str(e["side"]), str(e["kind"])
        i = round(float(e["time_s"]) * rate)
        row: dict[str, Any] = {"trial": trial, "side": side, "kind": kind, "time_s": float(e["time_s"])}
        if role:
            row["role"] = role[side]
        for key in ("HEE", "TOE"):
            p = motion.marker(f"{side}_{key}")
            if i - k < 0 or i + k >= len(p) or not np.all(np.isfinite(p[[i - k, i, i + k]])):
                continue
            z = su * p[:, up]
            seg = z[max(0, i - w):min(len(z), i + w + 1)]
            if np.isfinite(seg).sum() < 0.5 * len(seg):
                continue  # no stance seen: the minimum would be meaningless
            name = "heel" if key == "HEE" else "toe"
            row[f"{name}_height_mm"] = 1000.0 * float(z[i] - np.nanmin(seg))
            row[f"{name}_vz_mm_s"] = 1000.0 * float(z[i + k] - z[i - k]) * rate / (2 * k)
            row[f"{name}_vx_mm_s"] = 1000.0 * sf * float(p[i + k, fw] - p[i - k, fw]) * rate / (2 * k)
        if "heel_height_mm" in row or "toe_height_mm" in row:
            rows.append(row)
    return rows


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Median and IQR of every measure, per event kind."""
    out: dict[str, Any] = {}
    for kind in ("heel_strike", "toe_off"):
        rk = [r for r in rows if r["kind"] == kind]
        d: dict[str, Any] = {"n_events": len(rk)}
        keys = ("heel_height_mm", "heel_vz_mm_s") if kind == "heel_strike" else \
            ("heel_height_mm", "heel_vz_mm_s", "heel_vx_mm_s", "toe_height_mm", "toe_vz_mm_s", "toe_vx_mm_s")
        for key in keys:
            v = np.array([r[key] for r in rk if key in r], float)
            if v.size:
                q25, med, q75 = np.percentile(v, [25, 50, 75])
                d[key] = {"median": float(med), "q25": float(q25), "q75": float(q75), "n": int(v.size)}
        out[kind] = d
    return out


def real_rows() -> list[dict[str, Any]] | None:
    if not SHARED.is_dir():
        return None
    rows: list[dict[str, Any]] = []
    for path in sorted(SHARED.glob("*/*.npz")):
        if path.stem in SKIP:
            continue
        with np.load(path, allow_pickle=False) as z:
            if "fp_events" not in z.files or len(z["fp_events"]) == 0:
                continue
            fp = [{"side": str(e["side"]), "kind": str(e["kind"]), "time_s": float(e["time_s"])} for e in z["fp_events"]]
        mo = map_to_model(load_motion(path))
        rows += event_rows(mo, fp, path.stem)
    return rows


def generated_rows(pattern: str, seeds: int) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for seed in range(seeds):
        par = GaitParams(pattern=pattern)  # type: ignore[arg-type]
        g = generate_gait(par, seed=seed)
        role = None
        if pattern not in ("healthy", "slow"):
            role = {s: ("affected" if s == par.affected_side else "unaffected") for s in "LR"}
        rows += event_rows(g.motion, g.events, f"{pattern}_seed{seed}", role)
    return rows


def resampled_markers(motion: Motion, rate_hz: float) -> Markers:
    """The motion's markers linearly interpolated at ``rate_hz`` from t = 0 (no noise)."""
    t, pos = downsample(motion.time_s, motion.positions_m, rate_hz)
    n, m = t.size, pos.shape[1]
    return Markers(labels=list(motion.names), time_s=t, position_m=pos,
                   centroid_px=np.full((n, m, 2), np.nan, np.float32), confidence=np.ones((n, m), np.float32),
                   filled=np.zeros((n, m), bool), valid=np.ones(n, bool), frame="lab",
                   vertical_axis=motion.vertical_axis, progression_axis=motion.progression_axis)


def event_timing(pattern: str, seeds: int, rate_hz: float = 30.0) -> dict[str, Any]:
    """events-gradient (default thresholds) against the generator's truth events: per kind, the
    mean and mean absolute timing error, ms, and the matched / truth event counts."""
    err: dict[str, list[float]] = {"heel_strike": [], "toe_off": []}
    n_truth = dict.fromkeys(err, 0)
    for seed in range(seeds):
        g = generate_gait(GaitParams(pattern=pattern), seed=seed)  # type: ignore[arg-type]
        det = gradient_events(prepare(resampled_markers(g.motion, rate_hz)))
        for truth, d in match_events(det, g.events):
            n_truth[truth["kind"]] += 1
            if d is not None:
                err[truth["kind"]].append(1000.0 * (d["time_s"] - truth["time_s"]))
    return {k: {"mean_ms": float(np.mean(v)) if v else None, "mae_ms": float(np.mean(np.abs(v))) if v else None,
                "n_matched": len(v), "n_truth": n_truth[k]} for k, v in err.items()}


def fmt(name: str, s: dict[str, Any]) -> str:
    lines = []
    for kind, d in s.items():
        parts = [f"{k} {v['median']:.0f} ({v['q25']:.0f}..{v['q75']:.0f})" for k, v in d.items() if isinstance(v, dict)]
        lines.append(f"  {name:<24} {kind:<11} n={d['n_events']:<3} " + "; ".join(parts))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=4, help="generated walks per pattern (seeds 0..N-1)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "generator_fidelity.json")
    a = ap.parse_args(argv)
    res: dict[str, Any] = {"stance_window_s": STANCE_WINDOW_S, "diff_s": DIFF_S, "seeds": a.seeds}
    print("median (IQR); heights above the stance minimum, mm; velocities mm/s")
    rr = real_rows()
    if rr is None:
        print(f"  real: skipped, {SHARED} not found", file=sys.stderr)
        res["real"] = None
    else:
        res["real"] = {"n_trials": len({r["trial"] for r in rr}), **summary(rr)}
        print(fmt("real", summary(rr)))
    gen: dict[str, Any] = {}
    for pattern in ("healthy", "hemiparetic"):
        rows = generated_rows(pattern, a.seeds)
        gen[pattern] = summary(rows)
        print(fmt(pattern, gen[pattern]))
        if any("role" in r for r in rows):
            for role in ("affected", "unaffected"):
                gen[f"{pattern}_{role}"] = summary([r for r in rows if r.get("role") == role])
                print(fmt(f"{pattern} {role}", gen[f"{pattern}_{role}"]))
    res["generated"] = gen
    print("events-gradient on generated truth at 30 Hz, detected - truth, ms: mean (MAE), matched / truth")
    timing: dict[str, Any] = {}
    for pattern in PATTERNS:
        timing[pattern] = event_timing(pattern, a.seeds)
        print(f"  {pattern:<12} " + "; ".join(
            f"{k} {v['mean_ms']:+.1f} ({v['mae_ms']:.1f}) {v['n_matched']}/{v['n_truth']}" for k, v in timing[pattern].items()))
    res["events_gradient_30hz"] = timing
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
