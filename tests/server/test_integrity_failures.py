"""A patient record that does not authenticate (changed outside the server) is left as it is,
named by its id in the log and the audit log, and everything else goes on: it stopped the server's
start (a legacy row), aborted a master key rotation or retirement with a 500 (a bound row), and
made the whole patient list a 500."""

from __future__ import annotations

from kinegait.server import crypto
from kinegait.server.models import AuditLog, Patient
from kinegait.server.service import Service
from sqlalchemy import select, update


def _integrity_audits(svc: Service) -> list[int | None]:
    with svc.sessions() as s:
        return list(s.scalars(select(AuditLog.patient_id).where(AuditLog.action == "patient.integrity")))


def _names(world) -> dict[int, str | None]:  # type: ignore[no-untyped-def]
    return {p["id"]: p["name"] for p in world.client.get("/api/v1/patients", headers=world.h("admin")).json()}


def test_a_legacy_row_that_does_not_open_does_not_stop_the_start(world, caplog) -> None:  # type: ignore[no-untyped-def]
    svc, a, b = world.svc, world.patients["A001"], world.patients["A002"]
    with svc.sessions() as s:
        env = crypto.seal_record(svc.keyring, {"name": "X"}, "not-its-pseudo-id")  # a legacy row that does not open
        s.execute(update(Patient).where(Patient.id == a).values(personal=env.ciphertext, wrapped_key=env.wrapped_key,
                                                               key_version=env.key_version, personal_bound=None))
        legacy = crypto.seal_record(svc.keyring, {"name": "Arthur Amberly"}, s.get(Patient, b).pseudo_id)  # type: ignore[union-attr]
        s.execute(update(Patient).where(Patient.id == b).values(personal=legacy.ciphertext,
                                                               wrapped_key=legacy.wrapped_key,
                                                               key_version=legacy.key_version, personal_bound=None))
        s.commit()
    with caplog.at_level("ERROR", logger="kinegait.server"):
        restarted = Service(svc.settings)  # raised CryptoError naming no table or row
    assert f"patient {a}:" in caplog.text
    assert _integrity_audits(restarted) == [a]
    with restarted.sessions() as s:
        rows = {p.id: p.personal_bound for p in s.scalars(select(Patient))}
    assert rows[a] is None and rows[b] is not None  # the good legacy row was bound, the bad one left
    names = _names(world)
    assert names[a] is None and names[b] == "Arthur Amberly"


def test_a_tampered_row_is_skipped_by_rotation_and_retirement(world, caplog) -> None:  # type: ignore[no-untyped-def]
    svc, a, b = world.svc, world.patients["A001"], world.patients["A002"]
    with svc.sessions() as s:
        bound_a = s.get(Patient, a).personal_bound  # type: ignore[union-attr]
        bound_b = s.get(Patient, b).personal_bound  # type: ignore[union-attr]
        s.execute(update(Patient).where(Patient.id == a).values(personal_bound=bound_b))
        s.commit()
    with caplog.at_level("ERROR", logger="kinegait.server"):
        out = svc.rotate_master_key()  # was a ServiceError 500 for the whole rotation
    assert out["skipped"] == [a] and out["records"] == len(world.patients) - 1
    assert f"patient {a}:" in caplog.text
    with svc.sessions() as s:
        versions = {p.id: p.key_version for p in s.scalars(select(Patient))}
    assert versions[a] == 1 and all(v == 2 for pid, v in versions.items() if pid != a)
    assert svc.retire_old_keys(grace_s=0) == []  # version 1 still opens patient a: kept
    assert 1 in svc.current_keyring().keys
    assert _integrity_audits(svc) == [a]
    names = _names(world)  # the list was a 500
    assert names[a] is None and names[b] == "Arthur Amberly"
    r = world.client.get(f"/api/v1/patients/{a}", headers=world.h("admin"))
    assert r.status_code == 500 and r.json()["detail"] == (f"patient {a}: personal fields cannot be shown "
                                                           "(integrity check failed)")
    with svc.sessions() as s:  # restored from a backup: the next rotation and retirement go through
        s.execute(update(Patient).where(Patient.id == a).values(personal_bound=bound_a))
        s.commit()
    assert svc.rotate_master_key()["skipped"] == []
    assert svc.retire_old_keys(grace_s=0) == [1, 2]
    assert _names(world)[a] == "Alice Ardent"
