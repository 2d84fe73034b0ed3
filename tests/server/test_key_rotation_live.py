"""``kinegait server rotate-key --retire`` run while the server runs (another process, the same
database and key file): the running server opens the re-wrapped records at once, and records it
stores afterwards stay readable after its restart."""

from __future__ import annotations

import secrets

import pytest
from fastapi.testclient import TestClient
from kinegait.server import crypto
from kinegait.server import service as service_mod
from kinegait.server.app import create_app
from kinegait.server.demo import synthetic_report
from kinegait.server.models import Patient
from kinegait.server.service import Service
from sqlalchemy import select


def test_running_server_follows_a_rotation_by_another_process(world) -> None:  # type: ignore[no-untyped-def]
    client = TestClient(create_app(service=world.svc), raise_server_exceptions=False)
    world.client = client
    admin = Service(world.svc.settings)  # the administration command's own Service
    assert admin.rotate_master_key()["active"] == 2
    assert admin.retire_old_keys() == [1]
    # The running server reads a record re-wrapped with version 2 (it held version 1 only) ...
    r = client.get(f"/api/v1/patients/{world.patients['A001']}", headers=world.h("docA"))
    assert r.status_code == 200, r.text
    assert r.json()["name"] == "Alice Ardent"
    # ... and wraps a new record with version 2, not the retired version 1.
    r = world.upload("dispA", "A900", synthetic_report("A900-v1", "A900", seed=90), personal={"name": "Nina New"})
    assert r.status_code == 201, r.text
    pid = r.json()["patient_id"]
    restarted = Service(world.svc.settings)
    assert sorted(restarted.keyring.keys) == [2]
    with restarted.sessions() as s:
        p = s.get(Patient, pid)
        assert p is not None and p.key_version == 2
        assert restarted.personal(p) == {"name": "Nina New"}


def test_retire_rewraps_a_record_committed_with_the_old_key_meanwhile(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    stale = crypto.Keyring(keys=dict(world.svc.keyring.keys), active=world.svc.keyring.active)
    admin = Service(world.svc.settings)
    admin.rotate_master_key()
    pseudo = secrets.token_hex(8)

    def late_commit(_s: float) -> None:
        # A server that wrapped its record's data key with version 1 just before the rotation
        # commits it while the retirement waits.
        env = crypto.seal_record(stale, {"name": "Late Larry"}, pseudo)
        with world.svc.sessions() as s:
            clinic_id = s.get(Patient, world.patients["A001"]).clinic_id  # type: ignore[union-attr]
            s.add(Patient(clinic_id=clinic_id, code="A901", pseudo_id=pseudo, personal=env.ciphertext,
                          wrapped_key=env.wrapped_key, key_version=env.key_version))
            s.commit()

    monkeypatch.setattr(service_mod.time, "sleep", late_commit)
    assert admin.retire_old_keys(grace_s=1.0) == [1]
    restarted = Service(world.svc.settings)
    with restarted.sessions() as s:
        p = s.scalar(service_mod.select(Patient).where(Patient.pseudo_id == pseudo))
        assert p is not None and p.key_version == 2
        assert restarted.personal(p) == {"name": "Late Larry"}


def test_rotation_of_a_key_from_the_environment_is_refused(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv(crypto.MASTER_KEY_ENV, crypto.b64e(world.svc.keyring.key(1)))
    svc = Service(world.svc.settings)
    assert svc.keyring.path is None
    with pytest.raises(crypto.CryptoError, match="rotate with a key file"):
        svc.rotate_master_key()
    with svc.sessions() as s:
        assert {p.key_version for p in s.scalars(service_mod.select(Patient))} == {1}


@pytest.mark.parametrize("step", ["rotate", "retire"])
def test_a_record_changed_during_the_rewrap_stays_readable(world, monkeypatch, step: str) -> None:  # type: ignore[no-untyped-def]
    """The review: the running server stored a patient's personal fields (a fresh data key) after
    the rotation had read the rows and before it wrote them; the rotation then wrote the re-wrap of
    the old data key over the new one, and the record could not be opened by any key."""
    pid = world.patients["A001"]
    admin = Service(world.svc.settings)
    real = crypto.rewrap
    if step == "retire":
        admin.rotate_master_key()

        def stale_server_writes(_s: float) -> None:  # during the grace period: a record wrapped with version 1
            with world.svc.sessions() as s:
                p = s.get(Patient, pid)
                env = real(crypto.Keyring(dict(admin.keyring.keys), 1),
                           crypto.Envelope(p.personal, p.wrapped_key, p.key_version),
                           service_mod.record_binding(p.id, p.clinic_id, p.code, p.pseudo_id))
                p.wrapped_key, p.key_version = env.wrapped_key, env.key_version
                s.commit()

        monkeypatch.setattr(service_mod.time, "sleep", stale_server_writes)
    fired: list[int] = []

    def rewrap(ring, env, context):  # type: ignore[no-untyped-def]
        if not fired:  # the server writes A001 after the rows were read, before they are written
            fired.append(1)
            with world.svc.sessions() as s:
                p = s.get(Patient, pid)
                world.svc.set_personal(p, {**world.svc.personal(p), "notes": "changed meanwhile"})
                s.commit()
        return real(ring, env, context)

    monkeypatch.setattr(service_mod.crypto, "rewrap", rewrap)
    if step == "rotate":
        admin.rotate_master_key()
    else:
        assert admin.retire_old_keys(grace_s=0) == [1]
    monkeypatch.setattr(service_mod.crypto, "rewrap", real)
    assert fired
    fresh = Service(world.svc.settings)  # after a restart: only the key file's versions
    with fresh.sessions() as s:
        for p in s.scalars(select(Patient)):
            fresh.personal(p)  # every record opens
        assert fresh.personal(s.get(Patient, pid))["notes"] == "changed meanwhile"
