"""The telerehab dispatcher and its outbox: retries, idempotency, sealing, and a server killed mid-cohort."""

from __future__ import annotations

import json
import random
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from kg_server_helpers import ServerProcess, commands_app  # type: ignore[import-not-found]
from kinegait.server.demo import synthetic_report
from kinegait.server.models import Visit
from kinegait.server.service import Service, Settings
from kinegait.stages.common.outbox import Outbox, SendResult, backoff_delay_s
from kinegait.stages.dispatch.telerehab import API_KEY_ENV, URL_ENV, Telerehab, build_upload, idempotency_key

from kinegait.artifacts import DispatchReceipt, GaitResult
from kinegait.stage import StageContext
from kinegait.testing import StageContractTests
from kinegait.trial import TrialInfo

PERSONAL = {"name": "Harriet Quimby", "date_of_birth": "1945-05-11", "mrn": "MRN-777", "notes": "left hemiparesis"}


class TestTelerehabContract(StageContractTests):
    stage_class = Telerehab


# ------------------------------------------------------------------------------ outbox
def test_backoff_grows_exponentially_with_jitter_and_cap() -> None:
    rng = random.Random(1)
    d = [backoff_delay_s(k, 0.5, 8.0, rng) for k in range(1, 8)]
    assert 0.25 <= d[0] <= 0.5 and 0.5 <= d[1] <= 1.0 and 1.0 <= d[2] <= 2.0
    assert all(x <= 8.0 for x in d) and d[-1] >= 4.0


def test_outbox_retries_until_delivered_and_never_duplicates(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "o.sqlite")
    assert (tmp_path / "o.sqlite").stat().st_mode & 0o077 == 0
    assert box.enqueue("k1", "t1", "http://x", {"a": 1}, {"name": "N"}, False, [("f.bin", "x/y", b"123")])
    assert not box.enqueue("k1", "t1", "http://x", {"a": 2}, None, False, []) # same key: ignored
    calls: list[str] = []
    slept: list[float] = []

    def flaky(item): # type: ignore[no-untyped-def]
        calls.append(item.key)
        assert box.files(item.key) == [("f.bin", "x/y", b"123")]
        return SendResult(ok=len(calls) >= 3, response={"visit_id": 5}, error="HTTP 503: down")

    got = box.deliver("k1", flaky, attempts=5, base_s=0.1, cap_s=1, deadline=time.time() + 60, sleep=slept.append)
    assert got.state == "sent" and got.attempts == 2 and got.response == {"visit_id": 5}
    assert len(calls) == 3 and len(slept) == 2 and slept[1] > slept[0] * 0.9
    assert got.personal is None and box.files("k1") == [] # wiped once delivered
    again = box.deliver("k1", flaky, attempts=5, base_s=0.1, cap_s=1, deadline=time.time() + 60, sleep=slept.append)
    assert again.state == "sent" and len(calls) == 3 # a sent row is never sent again


def test_outbox_rejects_permanently_and_leases(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "o.sqlite")
    box.enqueue("k", "t", "", {}, None, False, [])
    got = box.deliver("k", lambda i: SendResult(ok=False, error="HTTP 422: schema", permanent=True), attempts=5,
                      base_s=0.01, cap_s=0.01, deadline=time.time() + 5, sleep=lambda s: None)
    assert got.state == "rejected" and got.attempts == 1 and "schema" in got.last_error
    assert box.requeue_rejected() == 1
    assert box.claim("k") and not box.claim("k") # a second worker cannot take a leased row
    assert box.counts() == {"pending": 1, "sent": 0, "rejected": 0}


def test_upload_document_keeps_personal_fields_out_of_the_report() -> None:
    trial = TrialInfo(trial_id="t1", subject_id="S9", manifest={"subject": "P-9", "visit": "week2",
                                                                 "visit_date": "2026-03-01", **PERSONAL})
    rep = synthetic_report("t1", "S9", manifest=dict(trial.manifest))
    meta, personal = build_upload(rep, trial, None, {f: f for f in PERSONAL}, "subject")
    assert personal == PERSONAL
    text = json.dumps(meta)
    assert all(v not in text for v in PERSONAL.values())
    assert meta["patient"] == {"code": "P-9"} and meta["visit"] == {"label": "week2", "date": "2026-03-01"}
    k1 = idempotency_key(meta["report"], [("a", "x", b"1")])
    assert k1 == idempotency_key(json.loads(json.dumps(meta["report"], sort_keys=True)), [("a", "x", b"1")])
    assert k1 != idempotency_key(meta["report"], [("a", "x", b"2")])


# ------------------------------------------------------------------------------ against a real server
def _server_db(tmp: Path) -> tuple[str, Path, str]:
    db, key = f"sqlite:///{tmp / 'srv.db'}", tmp / "srv.key"
    svc = Service(Settings(db_url=db, key_file=key, argon2_time_cost=1, argon2_memory_kib=1024))
    svc.create_clinic("Clinic A")
    api_key = svc.create_api_key("Clinic A")[1]
    svc.engine.dispose()
    return db, key, api_key


def _gait(i: int) -> GaitResult:
    rep = synthetic_report(f"trial{i}", f"S{i % 3}", seed=i, speed_m_per_s=0.8 + 0.05 * i)
    cyc = np.full((2, 3, 101), 20.0) + np.sin(np.linspace(0, np.pi, 101)) * 40
    return GaitResult(report=rep, cycle_knee_deg=cyc)


def _ctx(i: int, out: Path) -> StageContext:
    man = {"subject": f"S{i % 3}", "visit": f"week{i}", "visit_date": f"2026-01-{10 + i:02d}",
           **{k: f"{v} {i % 3}" if k != "date_of_birth" else v for k, v in PERSONAL.items()}}
    return StageContext(trial=TrialInfo(trial_id=f"trial{i}", subject_id=f"S{i % 3}", manifest=man), node="tr",
                        out_dir=out)


def _receipt(i: int, out: Path) -> DispatchReceipt:
    d = out / f"trial{i}"
    d.mkdir(parents=True, exist_ok=True)
    (d / "report.html").write_text(f"<html>trial {i}</html>")
    (d / "trajectories.c3d").write_bytes(bytes([i]) * 100)
    (d / "gait.json").write_text("{}")
    return DispatchReceipt(destination=str(d), items=[{"kind": k, "path": str(d / k)} for k in
                                                       ("report.html", "trajectories.c3d", "gait.json")])


def _visits(db: str, key: Path) -> list[tuple[str, int]]:
    svc = Service(Settings(db_url=db, key_file=key, create_key=False))
    try:
        with svc.sessions() as s:
            return [(v.trial, len(v.artifacts)) for v in s.query(Visit).order_by(Visit.trial)]
    finally:
        svc.engine.dispose()


@pytest.mark.slow
def test_server_killed_mid_cohort_nothing_lost_nothing_duplicated(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    db, key, api_key = _server_db(tmp_path)
    srv = ServerProcess(db, key)
    monkeypatch.setenv(URL_ENV, srv.url)
    monkeypatch.setenv(API_KEY_ENV, api_key)
    out = tmp_path / "out"
    stage = Telerehab({"attempts": 6, "backoff_base_s": 0.3, "backoff_max_s": 2.0, "max_wait_s": 1.5,
                       "timeout_s": 5.0})
    srv.start()
    receipts = []
    try:
        for i in range(2): # server up
            receipts.append(stage.run(_ctx(i, out), gait=_gait(i), files=_receipt(i, out))["receipt"])
        assert [r.queued for r in receipts] == [0, 0]
        srv.kill() # the server dies in the middle of the cohort
        for i in range(2, 4):
            receipts.append(stage.run(_ctx(i, out), gait=_gait(i), files=_receipt(i, out))["receipt"])
        assert [r.queued for r in receipts[2:]] == [1, 1]
        assert receipts[3].items[0]["outbox_pending"] == 2 and receipts[3].items[0]["error"]
       # It comes back while trial 4 is retrying with backoff.
        restarter = threading.Timer(0.5, srv.start)
        restarter.start()
        slow = Telerehab({**stage.config.model_dump(), "max_wait_s": 60.0, "attempts": 40})
        receipts.append(slow.run(_ctx(4, out), gait=_gait(4), files=_receipt(4, out))["receipt"])
        restarter.join()
        assert receipts[4].queued == 0 and receipts[4].items[0]["attempts"] >= 1
        receipts.append(stage.run(_ctx(5, out), gait=_gait(5), files=_receipt(5, out))["receipt"])
       # The end of the cohort delivers what was queued while the server was down.
        stage.finalize_cohort(out, [])
        status = json.loads((out / "telerehab-status.json").read_text())
        assert status["counts"] == {"pending": 0, "sent": 6, "rejected": 0}, status
       # Dispatching the whole cohort again (a re-run) stores nothing twice.
        again = [stage.run(_ctx(i, out), gait=_gait(i), files=_receipt(i, out))["receipt"] for i in range(6)]
        assert all(r.queued == 0 for r in again)
    finally:
        srv.stop()
    got = _visits(db, key)
    assert got == [(f"trial{i}", 2) for i in range(6)] # each trial once, report.html + C3D, no gait.json
    raw = b"".join(p.read_bytes() for p in tmp_path.glob("srv.db*"))
    assert b"Harriet" not in raw and b"MRN-777" not in raw
    box = b"".join(p.read_bytes() for p in out.glob("telerehab-outbox.sqlite*"))
    assert b"Harriet" not in box # sent rows keep no personal data


@pytest.mark.slow
def test_lost_response_is_resent_without_duplicate_and_flush_command(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from kinegait.stages.commands.dispatch import register
    from typer.testing import CliRunner

    db, key, api_key = _server_db(tmp_path)
    srv = ServerProcess(db, key)
    monkeypatch.setenv(API_KEY_ENV, api_key)
    monkeypatch.delenv(URL_ENV, raising=False)
    out = tmp_path / "out"
    stage = Telerehab({"server_url": srv.url, "max_wait_s": 0.5, "attempts": 1})
   # Server down: both trials are queued, personal fields kept only in the outbox.
    for i in range(2):
        r = stage.run(_ctx(i, out), gait=_gait(i), files=_receipt(i, out))["receipt"]
        assert r.queued == 1
    app = commands_app(register)

    runner = CliRunner()
    res = runner.invoke(app, ["dispatch", "flush", str(out), "--max-time-s", "3", "--attempts", "1"])
    assert res.exit_code == 1 and "still queued 2" in res.output
    srv.start()
    try:
        res = runner.invoke(app, ["dispatch", "flush", str(out), "--max-time-s", "30"])
        assert res.exit_code == 0, res.output
        assert "sent 2, still queued 0" in res.output
       # The server stored a visit but its answer was lost: the row is sent again, stored once.
        box = Outbox(out / "telerehab-outbox.sqlite")
        k = box.items("sent")[0].key
        with box._db() as c:
            c.execute("UPDATE items SET state = 'pending' WHERE key = ?", (k,))
        res = runner.invoke(app, ["dispatch", "flush", str(out)])
        assert res.exit_code == 0 and "sent 1" in res.output
        assert box.get(k).response["created"] is False # type: ignore[union-attr]
        res = runner.invoke(app, ["dispatch", "status", str(out)])
        assert "queued 0, sent 2, rejected 0" in res.output
    finally:
        srv.stop()
    assert [t for t, _ in _visits(db, key)] == ["trial0", "trial1"]
