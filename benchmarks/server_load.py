"""Tele-rehabilitation server load: uploads per second and report-query latency at 1,000 patients x 20 visits.

For each database (SQLite file; PostgreSQL when ``--pg-url`` or ``KINEGAIT_TEST_PG_URL`` is set;
its tables are DROPPED, use a throw-away database):

1. bulk-load 1,000 patients (10 clinics, personal fields envelope-encrypted) x 20 visits (schema-
   valid synthetic reports, with their per-visit measures) straight into the database;
2. start a real server (``python -m kinegait.server``, uvicorn, one process) on 127.0.0.1;
3. upload N further visits over HTTP (multipart, sealed personal fields, a 20 kB report.html
   artifact) from C concurrent clients: uploads per second and latency percentiles;
4. as a clinician, query random own-clinic patients: visit list, one visit's full report,
   progress series, and the patient list (decrypting its 100 names): p50/p95 latency.

Prints the figures and writes ``benchmarks/results/server_load.json``. Loopback only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import secrets
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "server_load.json"
PASSWORD = "benchmark password"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bulk_load(db_url: str, key_file: Path, n_patients: int, n_visits: int, n_clinics: int) -> dict[str, Any]:
    """Fill the database directly (same tables and encryption as uploads); returns ids and timing."""
    from kinegait.server import crypto, metrics
    from kinegait.server.db import make_engine
    from kinegait.server.demo import synthetic_report
    from kinegait.server.models import Patient, Visit
    from kinegait.server.service import Service, Settings
    from sqlalchemy import insert, inspect, text

    if db_url.startswith("postgres"):
        eng = make_engine(db_url)
        with eng.begin() as conn:
            for t in inspect(conn).get_table_names():
                conn.execute(text(f'DROP TABLE IF EXISTS "{t}" CASCADE'))
        eng.dispose()
    t0 = time.perf_counter()
    svc = Service(Settings(db_url=db_url, key_file=key_file))
    clinics = [svc.create_clinic(f"Clinic {c}").id for c in range(n_clinics)]
    svc.create_user("bench-doc", PASSWORD, "clinician", clinic="Clinic 0")
    api_key = svc.create_api_key("Clinic 0", "bench")[1]
    # 20 distinct reports reused across patients (uniqueness of a visit is per patient).
    templates = []
    for k in range(n_visits):
        rep = synthetic_report(f"visit{k}", "P", seed=k, speed_m_per_s=0.7 + 0.02 * k, duration_s=3.5,
                               knee_scale_l=0.7 + 0.01 * k)
        cyc = metrics.cycle_knee_from_report(rep)
        h = crypto.hashlib.sha256(json.dumps(rep, sort_keys=True).encode()).hexdigest()
        templates.append((rep, cyc, h, metrics.visit_measures(rep, cyc)))
    ids: dict[int, list[int]] = {}
    with svc.sessions() as s:
        for i in range(n_patients):
            p = Patient(clinic_id=clinics[i % n_clinics], code=f"P{i:05d}", pseudo_id=secrets.token_hex(8))
            svc.set_personal(p, {"name": f"Person {i}", "date_of_birth": "1950-01-01", "mrn": f"M{i}"})
            s.add(p)
        s.commit()
        patients = [(p.id, p.clinic_id) for p in s.query(Patient)]
    rows = []
    for pid, cid in patients:
        ids.setdefault(cid, []).append(pid)
        for k, (rep, cyc, h, meas) in enumerate(templates):
            rows.append({"patient_id": pid, "content_hash": h, "idempotency_key": None, "trial": rep["trial"],
                         "label": f"week{k}", "condition": "bench", "visit_date": f"2026-{1 + k // 28:02d}-"
                         f"{1 + k % 28:02d}", "report": rep, "cycle_knee": cyc, "spec": "", "provenance": {},
                         **meas})
    with svc.engine.begin() as conn:
        for a in range(0, len(rows), 2000):
            conn.execute(insert(Visit), rows[a:a + 2000])
    svc.engine.dispose()
    return {"load_s": time.perf_counter() - t0, "own_patients": ids[clinics[0]], "api_key": api_key,
            "rows": len(rows)}


class Server:
    def __init__(self, db_url: str, key_file: Path, log: Path) -> None:
        import httpx

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(log, "ab")
        env = {k: v for k, v in os.environ.items() if k != "KINEGAIT_MASTER_KEY"}
        self.proc = subprocess.Popen([sys.executable, "-m", "kinegait.server", "--db", db_url, "--key-file",
                                      str(key_file), "--port", str(self.port), "--log-level", "warning"],
                                     stdout=self.log, stderr=subprocess.STDOUT, env=env)
        for _ in range(300):
            try:
                if httpx.get(self.url + "/api/v1/health", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError(f"server did not start; see {log}")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(20)
        self.log.close()


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def bench_uploads(url: str, api_key: str, n_total: int, n: int, clients: int, budget_s: float) -> dict[str, Any]:
    """``n`` new visits for existing patients of clinic 0 (codes P00000, P00010, ...)."""
    import httpx
    from kinegait.server.crypto import seal_for
    from kinegait.server.demo import synthetic_report

    pub = httpx.get(url + "/api/v1/transport-key").json()["public_key"]
    artifact = os.urandom(20_000)
    jobs = []
    for j in range(n):
        rep = synthetic_report(f"up{j}", f"P{j:05d}", seed=1000 + j, duration_s=3.5)
        meta = {"patient": {"code": f"P{(j * 10) % n_total:05d}",
                            "sealed": seal_for(pub, {"name": f"Person {j}"})},
                "report": rep, "visit": {"label": "bench", "date": "2026-06-01"}}
        jobs.append(json.dumps(meta))
    lat: list[float] = []
    lock = threading.Lock()
    status: dict[int, int] = {}
    stop_at = time.perf_counter() + budget_s

    def worker(chunk: list[str]) -> None:
        with httpx.Client(timeout=60) as c:
            for meta in chunk:
                if time.perf_counter() > stop_at:
                    return
                t = time.perf_counter()
                r = c.post(url + "/api/v1/visits", data={"metadata": meta},
                           files=[("files", ("report.html", artifact, "text/html"))],
                           headers={"Authorization": f"Bearer {api_key}"})
                dt = time.perf_counter() - t
                with lock:
                    lat.append(dt)
                    status[r.status_code] = status.get(r.status_code, 0) + 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker, args=(jobs[i::clients],)) for i in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    return {"uploads": len(lat), "clients": clients, "wall_s": wall, "uploads_per_s": len(lat) / wall,
            "p50_ms": 1000 * pct(lat, 50), "p95_ms": 1000 * pct(lat, 95), "status": status}


def bench_queries(url: str, patients: list[int], n: int, budget_s: float) -> dict[str, Any]:
    import httpx

    rng = random.Random(0)
    with httpx.Client(timeout=60) as c:
        tok = c.post(url + "/api/v1/auth/token", json={"username": "bench-doc", "password": PASSWORD}
                     ).json()["access_token"]
        h = {"Authorization": f"Bearer {tok}"}
        out: dict[str, Any] = {}
        kinds = {"visit_list": lambda p: f"/api/v1/patients/{p}/visits",
                 "progress": lambda p: f"/api/v1/patients/{p}/progress",
                 "visit_report": None, "patient_list": lambda p: "/api/v1/patients"}
        visit_ids: dict[int, list[int]] = {}
        for kind, path in kinds.items():
            lat = []
            stop_at = time.perf_counter() + budget_s
            reps = n if kind != "patient_list" else max(20, n // 10)
            for _ in range(reps):
                if time.perf_counter() > stop_at:
                    break
                p = rng.choice(patients)
                if kind == "visit_report":
                    if p not in visit_ids:
                        visit_ids[p] = [v["id"] for v in c.get(url + f"/api/v1/patients/{p}/visits", headers=h).json()]
                    target = f"/api/v1/visits/{rng.choice(visit_ids[p])}"
                else:
                    target = path(p)  # type: ignore[misc]
                t = time.perf_counter()
                r = c.get(url + target, headers=h)
                lat.append(time.perf_counter() - t)
                assert r.status_code == 200, (target, r.status_code, r.text[:200])
            out[kind] = {"n": len(lat), "p50_ms": 1000 * pct(lat, 50), "p95_ms": 1000 * pct(lat, 95)}
    return out


def run_db(name: str, db_url: str, tmp: Path, args: argparse.Namespace) -> dict[str, Any]:
    key = tmp / f"{name}.key"
    print(f"[{name}] bulk-loading {args.patients} patients x {args.visits} visits ...", flush=True)
    loaded = bulk_load(db_url, key, args.patients, args.visits, args.clinics)
    print(f"[{name}] loaded {loaded['rows']} visits in {loaded['load_s']:.1f} s", flush=True)
    srv = Server(db_url, key, tmp / f"{name}-server.log")
    try:
        up = bench_uploads(srv.url, loaded["api_key"], args.patients, args.uploads, args.clients,
                           args.budget_s)
        print(f"[{name}] uploads: {up['uploads_per_s']:.1f}/s with {up['clients']} clients "
              f"(p50 {up['p50_ms']:.1f} ms, p95 {up['p95_ms']:.1f} ms, status {up['status']})", flush=True)
        q = bench_queries(srv.url, loaded["own_patients"], args.queries, args.budget_s)
        for k, v in q.items():
            print(f"[{name}] query {k}: p50 {v['p50_ms']:.1f} ms, p95 {v['p95_ms']:.1f} ms (n={v['n']})", flush=True)
    finally:
        srv.stop()
    return {"db": name, "patients": args.patients, "visits_per_patient": args.visits, "bulk_load_s": loaded["load_s"],
            "uploads": up, "queries": q}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--patients", type=int, default=1000)
    ap.add_argument("--visits", type=int, default=20)
    ap.add_argument("--clinics", type=int, default=10)
    ap.add_argument("--uploads", type=int, default=300, help="HTTP uploads measured")
    ap.add_argument("--clients", type=int, default=4, help="concurrent upload clients")
    ap.add_argument("--queries", type=int, default=300, help="queries per kind")
    ap.add_argument("--budget-s", type=float, default=60.0, help="time limit per measured phase, s")
    ap.add_argument("--pg-url", default=os.environ.get("KINEGAIT_TEST_PG_URL", ""),
                    help="PostgreSQL URL (tables are dropped!); default $KINEGAIT_TEST_PG_URL")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    # The load average says how much other work shared the CPUs (the figures scale with it).
    results: dict[str, Any] = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                                           "platform": platform.platform(), "loadavg_start": os.getloadavg()},
                               "runs": {}}
    with tempfile.TemporaryDirectory(prefix="kg-server-bench-") as d:
        tmp = Path(d)
        results["runs"]["sqlite"] = run_db("sqlite", f"sqlite:///{tmp / 'bench.db'}", tmp, args)
        if args.pg_url:
            results["runs"]["postgresql"] = run_db("postgresql", args.pg_url, tmp, args)
        else:
            print("[postgresql] skipped: no --pg-url / KINEGAIT_TEST_PG_URL", flush=True)
    results["machine"]["loadavg_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
