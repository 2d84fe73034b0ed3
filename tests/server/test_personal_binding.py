"""A patient's sealed personal fields are bound to their row (id, clinic, code, pseudonymous id).

They were sealed with the pseudonymous id alone as associated data: anyone able to write the
database could swap two patients' sealed fields together with their pseudonymous ids, and each
patient's visits then showed the other's name, date of birth and MRN. Records stored before
(``personal_bound`` NULL, Alembic 0003) stay readable and are re-bound when the server starts and
at a key rotation.
"""

from __future__ import annotations

import secrets
from pathlib import Path

from kinegait.server import crypto
from kinegait.server.db import make_engine, migrate
from kinegait.server.models import Clinic, Patient
from kinegait.server.service import Service, record_binding
from sqlalchemy import select, update

COLS = ("personal", "wrapped_key", "key_version", "personal_bound", "pseudo_id")


def _swap(svc: Service, a: int, b: int, cols: tuple[str, ...]) -> None:
    """What an attacker with write access to the database does: exchange two rows' columns."""
    with svc.sessions() as s:
        ra, rb = s.get(Patient, a), s.get(Patient, b)
        assert ra is not None and rb is not None
        va, vb = {c: getattr(ra, c) for c in cols}, {c: getattr(rb, c) for c in cols}
        s.expunge_all()
        if "pseudo_id" in cols:  # unique: through a temporary value
            s.execute(update(Patient).where(Patient.id == a).values(pseudo_id="tmp-" + secrets.token_hex(4)))
        s.execute(update(Patient).where(Patient.id == b).values(**va))
        s.execute(update(Patient).where(Patient.id == a).values(**vb))
        s.commit()


def test_swapped_personal_fields_are_refused_naming_the_record(world, caplog) -> None:  # type: ignore[no-untyped-def]
    a, b = world.patients["A001"], world.patients["A002"]
    assert world.client.get(f"/api/v1/patients/{a}", headers=world.h("docA")).json()["name"] == "Alice Ardent"
    with world.svc.sessions() as s:
        pseudo = {pid: s.get(Patient, pid).pseudo_id for pid in (a, b)}  # type: ignore[union-attr]
    _swap(world.svc, a, b, COLS)
    for pid, other in ((a, "Arthur"), (b, "Alice")):
        caplog.clear()
        with caplog.at_level("ERROR", logger="kinegait.server"):
            r = world.client.get(f"/api/v1/patients/{pid}", headers=world.h("docA"))
        assert r.status_code == 500, r.text
        assert other not in r.text  # the other patient's name is not shown as this one's
        # the answer names the record only; the details (pseudonymous ids) are in the server's log
        assert r.json()["detail"] == f"patient {pid}: personal fields cannot be shown (integrity check failed)"
        assert not any(ps in r.text for ps in pseudo.values())
        assert f"patient {pid}: its personal fields were sealed for patient " in caplog.text
        assert "not for this record" in caplog.text
    _swap(world.svc, a, b, COLS)  # back as they were: readable again
    assert world.client.get(f"/api/v1/patients/{a}", headers=world.h("docA")).json()["name"] == "Alice Ardent"
    # the sealed fields alone (the binding column still names this record): they do not authenticate
    _swap(world.svc, a, b, COLS[:3])
    caplog.clear()
    with caplog.at_level("ERROR", logger="kinegait.server"):
        r = world.client.get(f"/api/v1/patients/{a}", headers=world.h("docA"))
    assert r.status_code == 500 and "Arthur" not in r.text
    assert r.json()["detail"] == f"patient {a}: personal fields cannot be shown (integrity check failed)"
    assert not any(ps in r.text for ps in pseudo.values()) and "cannot be opened" in caplog.text
    # the lists show these patients without their personal fields (was a 500 for the whole list)
    r = world.client.get("/app/patients", headers={"Cookie": f"kg_session={world.tokens['docA']}"})
    assert r.status_code == 200 and "Arthur" not in r.text and "Alice" not in r.text and "A001" in r.text
    listed = {p["id"]: p["name"] for p in world.client.get("/api/v1/patients", headers=world.h("docA")).json()}
    assert listed[a] is None and listed[b] is None  # both: each holds the other's sealed fields


def _legacy(svc: Service, pid: int, fields: dict[str, str]) -> None:
    """Make a record as the server before the binding stored it (pseudonymous id only, NULL binding)."""
    with svc.sessions() as s:
        p = s.get(Patient, pid)
        assert p is not None
        env = crypto.seal_record(svc.keyring, fields, p.pseudo_id)
        s.execute(update(Patient).where(Patient.id == pid).values(personal=env.ciphertext, wrapped_key=env.wrapped_key,
                                                                   key_version=env.key_version, personal_bound=None))
        s.commit()


def _bound(svc: Service, pid: int) -> tuple[str | None, str]:
    with svc.sessions() as s:
        p = s.get(Patient, pid)
        assert p is not None
        return p.personal_bound, record_binding(p.id, p.clinic_id, p.code, p.pseudo_id)


def test_records_stored_before_are_read_then_rebound(world) -> None:  # type: ignore[no-untyped-def]
    a, b = world.patients["A001"], world.patients["B001"]
    for pid in (a, b):
        _legacy(world.svc, pid, {"name": f"Old Record {pid}"})
    assert world.client.get(f"/api/v1/patients/{a}", headers=world.h("docA")).json()["name"] == f"Old Record {a}"
    assert _bound(world.svc, a)[0] is None  # readable as it is, marked legacy
    world.svc.rotate_master_key()  # a rotation re-binds
    got, expected = _bound(world.svc, a)
    assert got == expected
    _legacy(world.svc, b, {"name": "Older Record"})
    restarted = Service(world.svc.settings)  # so does a start
    got, expected = _bound(restarted, b)
    assert got == expected
    with restarted.sessions() as s:
        assert restarted.personal(s.get(Patient, b))["name"] == "Older Record"  # type: ignore[arg-type]
    assert restarted.rebind_legacy_records() == 0


def test_upgrade_from_0002_keeps_the_records(tmp_path: Path) -> None:
    """A database of the version before (Alembic 0002) with a record: migrated, readable, re-bound."""
    from kinegait.server.service import Settings

    url = f"sqlite:///{tmp_path / 'old.db'}"
    engine = make_engine(url)
    migrate(engine, "0002")
    ring = crypto.Keyring.load(tmp_path / "k.key", create=True)
    env = crypto.seal_record(ring, {"name": "Vera Veteran", "mrn": "MRN-1"}, "abcdef0123456789")
    with engine.begin() as c:
        c.exec_driver_sql("INSERT INTO clinics (id, name, created_at) VALUES (1, 'Old Clinic', '2026-01-01')")
        c.exec_driver_sql("INSERT INTO patients (id, clinic_id, code, pseudo_id, personal, wrapped_key, key_version, "
                          "created_at) VALUES (5, 1, 'P5', 'abcdef0123456789', ?, ?, ?, '2026-01-01')",
                          (env.ciphertext, env.wrapped_key, env.key_version))
    engine.dispose()
    svc = Service(Settings(db_url=url, key_file=tmp_path / "k.key", argon2_time_cost=1, argon2_memory_kib=1024))
    with svc.sessions() as s:
        p = s.scalar(select(Patient).where(Patient.code == "P5"))
        assert p is not None and p.personal_bound == record_binding(5, 1, "P5", "abcdef0123456789")
        assert svc.personal(p) == {"name": "Vera Veteran", "mrn": "MRN-1"}
        assert s.scalar(select(Clinic.name)) == "Old Clinic"
