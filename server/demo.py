"""Synthetic, schema-valid gait reports for tests, the benchmark and trying the viewer.

The knee angle follows the approximate normative curve (:func:`metrics.normative_knee_band`)
scaled per side, so asymmetry and progress show in the charts. Nothing here is measured data.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
from kinegait.server import metrics

from kinegait.gait_report import GaitReport


def synthetic_report(trial: str, subject: str, *, speed_m_per_s: float = 1.1, step_l_m: float = 0.55,
                     step_r_m: float = 0.6, knee_scale_l: float = 0.9, knee_scale_r: float = 1.0,
                     cycle_s: float = 1.1, duration_s: float = 5.0, rate_hz: float = 30.0, seed: int = 0,
                     manifest: dict[str, str] | None = None) -> dict[str, Any]:
    """A gait report (``GaitReport``-valid JSON dict) of a straight walk."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    norm = metrics.normative_knee_band()
    knee = {}
    events: list[dict[str, Any]] = []
    strides: list[dict[str, Any]] = []
    steps: list[dict[str, Any]] = []
    for side, offset, scale in (("R", 0.2, knee_scale_r), ("L", 0.2 + cycle_s / 2, knee_scale_l)):
        phase = ((t - offset) / cycle_s) % 1.0 * 100.0
        knee[side] = (np.interp(phase, norm["pct"], norm["mean"]) * scale + rng.normal(0, 0.5, t.size)).round(2)
        hs = np.arange(offset, duration_s - 1e-9, cycle_s)
        for a in hs:
            events.append({"side": side, "kind": "heel_strike", "time_s": round(float(a), 4)})
            if a + 0.6 * cycle_s < duration_s:
                events.append({"side": side, "kind": "toe_off", "time_s": round(float(a + 0.6 * cycle_s), 4)})
        for a, b in itertools.pairwise(hs):
            strides.append({"side": side, "start_s": round(float(a), 4), "end_s": round(float(b), 4),
                            "length_m": round(step_l_m + step_r_m, 4), "duration_s": round(float(b - a), 4),
                            "stance_s": round(0.6 * cycle_s, 4), "swing_s": round(0.4 * cycle_s, 4),
                            "stance_pct": 60.0, "swing_pct": 40.0})
    hs_all = sorted((e for e in events if e["kind"] == "heel_strike"), key=lambda e: e["time_s"])
    for a, b in itertools.pairwise(hs_all):
        length = step_l_m if b["side"] == "L" else step_r_m
        steps.append({"side": b["side"], "start_s": a["time_s"], "end_s": b["time_s"],
                      "length_m": round(length + float(rng.normal(0, 0.005)), 4)})

    def stat(vals: list[float]) -> dict[str, Any]:
        arr = np.asarray(vals, float)
        return {"mean": float(arr.mean()) if arr.size else None, "sd": float(arr.std(ddof=1)) if arr.size > 1 else None,
                "n": int(arr.size)}

    per_side = {"step_length_m": {s: stat([x["length_m"] for x in steps if x["side"] == s]) for s in "LR"},
                "stride_time_s": {s: stat([x["duration_s"] for x in strides if x["side"] == s]) for s in "LR"},
                "stance_pct": {s: stat([x["stance_pct"] for x in strides if x["side"] == s]) for s in "LR"}}
    si = {k: metrics.symmetry_index(v["L"]["mean"], v["R"]["mean"]) for k, v in per_side.items()}
    report = {
        "trial": trial, "subject": subject, "manifest": dict(manifest or {}),
        "events": sorted(events, key=lambda e: e["time_s"]), "steps": steps, "strides": strides,
        "knee_angle": {"time_s": t.round(4).tolist(), "L": knee["L"].tolist(), "R": knee["R"].tolist()},
        "summary": {"cadence_steps_per_min": 120.0 / cycle_s, "speed_m_per_s": speed_m_per_s,
                    "step_length_m": stat([x["length_m"] for x in steps]),
                    "stride_length_m": stat([x["length_m"] for x in strides]),
                    "stride_time_s": stat([x["duration_s"] for x in strides]),
                    "stance_pct": stat([60.0] * len(strides)), "swing_pct": stat([40.0] * len(strides)),
                    "per_side": per_side, "symmetry_index_pct": si},
        "quality": {"markers_found": {}, "filled_fraction": 0.0, "notes": ["synthetic report"]},
        "provenance": {"pipeline": "synthetic", "kinegait": "demo"},
    }
    return GaitReport.model_validate(report).model_dump(mode="json")


def load_demo(svc: Any, clinic: str, n_patients: int, n_visits: int) -> int:
    """Store synthetic patients with weekly visits that improve over time; returns visits stored."""
    import datetime as dt

    from kinegait.server.models import Clinic
    from kinegait.server.service import Principal
    from sqlalchemy import select

    with svc.sessions() as s:
        c = s.scalar(select(Clinic).where(Clinic.name == clinic))
    if c is None:
        c = svc.create_clinic(clinic)
    who = Principal(kind="apikey", role="dispatcher", name="demo", clinic_id=c.id, scopes=("upload",))
    first = dt.date(2026, 1, 5)
    names = ["Ada Lovelace", "Alan Turing", "Grace Hopper", "Edsger Dijkstra", "Barbara Liskov"]
    n = 0
    for i in range(n_patients):
        code = f"DEMO{i + 1:03d}"
        for k in range(n_visits):
            progress = k / max(1, n_visits - 1)
            rep = synthetic_report(f"{code}-w{k}", code, speed_m_per_s=0.7 + 0.4 * progress + 0.05 * i,
                                   step_l_m=0.45 + 0.1 * progress, step_r_m=0.58, knee_scale_l=0.7 + 0.25 * progress,
                                   seed=100 * i + k, manifest={"visit": f"week{2 * k}", "condition": "post-stroke"})
            personal = {"name": names[i % len(names)] + (f" {i // len(names) + 1}" if i >= len(names) else ""),
                        "date_of_birth": f"19{50 + i:02d}-03-1{i % 9}", "mrn": f"MRN{7000 + i}",
                        "notes": "synthetic demo patient"}
            svc.upload_visit(who, {"patient": {"code": code, "personal": personal}, "report": rep,
                                   "visit": {"label": f"week{2 * k}", "date": (first + dt.timedelta(weeks=2 * k))
                                             .isoformat(), "condition": "post-stroke"}},
                             [("report.html", "text/html", f"<html><body>{code} week {2 * k}</body></html>".encode())])
            n += 1
    return n
