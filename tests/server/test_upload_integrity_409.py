"""An upload with personal fields for a patient whose stored record does not authenticate is refused
for good (409 naming the patient id, audited), not answered 500, which the dispatcher retried on
every run; the dispatcher rejects the row with that message (review 3, item 7)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from kinegait.server.app import create_app
from kinegait.server.demo import synthetic_report
from kinegait.server.models import AuditLog, Patient
from kinegait.stages.common.outbox import Outbox
from kinegait.stages.dispatch.telerehab import Sender
from sqlalchemy import select, update


def _break(world, code: str) -> int:  # type: ignore[no-untyped-def]
    a, b = world.patients[code], world.patients["A002"]
    with world.svc.sessions() as s:
        s.execute(update(Patient).where(Patient.id == a).values(personal_bound=s.get(Patient, b).personal_bound))
        s.commit()
    return a


def test_the_upload_is_refused_for_good_naming_the_patient(world) -> None:  # type: ignore[no-untyped-def]
    pid = _break(world, "A001")
    with world.svc.sessions() as s:
        pseudo = s.get(Patient, pid).pseudo_id
    r = world.upload("dispA", "A001", synthetic_report("A001-v9", "A001", seed=99), personal={"name": "Alice Ardent"})
    assert r.status_code == 409, r.text
    assert r.json()["code"] == "patient_integrity"
    assert f"patient {pid}:" in r.json()["detail"] and pseudo not in r.text
    with world.svc.sessions() as s:
        rows = s.scalars(select(AuditLog).where(AuditLog.action == "patient.integrity",
                                                AuditLog.patient_id == pid)).all()
    assert rows and pseudo not in rows[-1].detail
    r = world.upload("dispA", "A001", synthetic_report("A001-v10", "A001", seed=98))  # without personal fields
    assert r.status_code == 201


def test_the_dispatcher_rejects_the_row_with_that_message(world, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    pid = _break(world, "A001")
    client = TestClient(create_app(service=world.svc))
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: client)
    box = Outbox(tmp_path / "o.sqlite")
    box.enqueue("k-int", "t1", "", {"patient": {"code": "A001"}, "report": synthetic_report("A001-v11", "A001", seed=97)},
                {"name": "Alice Ardent"}, False, [])
    got = box.deliver("k-int", Sender("http://127.0.0.1:8765", world.tokens["dispA"], outbox=box), attempts=3,
                      base_s=0, cap_s=0, deadline=1e18)
    assert got.state == "rejected" and got.attempts == 1
    assert got.last_error.startswith("HTTP 409:") and f"patient {pid}:" in got.last_error
