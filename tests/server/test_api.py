"""Uploads (idempotency, corrupted input), progress series, artifacts, encryption at rest, rotation, TLS."""

from __future__ import annotations

import datetime as dt
import itertools
import json
from pathlib import Path

import pytest
from kinegait.server import crypto
from kinegait.server.demo import synthetic_report
from kinegait.server.models import Patient, Visit
from kinegait.server.service import Service, Settings

NAME = "Alice Ardent"


def _count(w, model) -> int:  # type: ignore[no-untyped-def]
    with w.svc.sessions() as s:
        return s.query(model).count()


def test_same_report_twice_is_stored_once(world) -> None:  # type: ignore[no-untyped-def]
    rep = synthetic_report("A001-v2", "A001", seed=7, speed_m_per_s=1.2)
    before = _count(world, Visit)
    r1 = world.upload("dispA", "A001", rep, files=[("report.html", b"<html>v2</html>")])
    r2 = world.upload("dispA", "A001", rep, files=[("report.html", b"<html>v2</html>"), ("trial.c3d", b"C3D")])
    assert (r1.status_code, r2.status_code) == (201, 200)
    assert r1.json()["visit_id"] == r2.json()["visit_id"] and r2.json()["created"] is False
    assert r2.json()["artifacts_added"] == 1  # the C3D came with the second upload only
    assert _count(world, Visit) == before + 1
    # The same idempotency key with a re-serialised report (other key order) is the same visit.
    r3 = world.upload("dispA", "A001", json.loads(json.dumps(rep, sort_keys=True)), idempotency_key="k-1")
    assert r3.status_code == 200 and r3.json()["visit_id"] == r1.json()["visit_id"]
    # The same report from another clinic is another patient's visit, not a duplicate.
    r4 = world.upload("dispB", "A001", rep)
    assert r4.status_code == 201 and r4.json()["patient_id"] != r1.json()["patient_id"]
    # A re-rendered artifact of the same report does not replace the stored one, and says so.
    r5 = world.upload("dispA", "A001", rep, files=[("report.html", b"<html>re-rendered</html>")])
    assert r5.status_code == 200 and r5.json()["artifacts_kept"] == ["report.html"]
    vid = r1.json()["visit_id"]
    assert world.client.get(f"/api/v1/visits/{vid}/artifacts/report.html", headers=world.h("docA")).content == \
        b"<html>v2</html>"


def test_upload_creates_patient_with_sealed_personal_fields(world) -> None:  # type: ignore[no-untyped-def]
    rep = synthetic_report("A009-v1", "A009", seed=9)
    r = world.upload("dispA", "A009", rep, personal={"name": "Zed Zimmer", "mrn": "Z-9"})
    assert r.status_code == 201
    got = world.client.get(f"/api/v1/patients/{r.json()['patient_id']}", headers=world.h("docA")).json()
    assert (got["name"], got["mrn"], got["code"]) == ("Zed Zimmer", "Z-9", "A009")
    # The clinician edits the notes: a write of personal data, audited and re-encrypted.
    p = world.client.patch(f"/api/v1/patients/{got['id']}", json={"notes": "uses a cane"}, headers=world.h("docA"))
    assert p.status_code == 200 and p.json()["notes"] == "uses a cane" and p.json()["name"] == "Zed Zimmer"


@pytest.mark.parametrize(("mutate", "status", "words"), [
    (lambda m: "{not json", 400, "not valid JSON"),
    (lambda m: json.dumps([1, 2]), 400, "JSON object"),
    (lambda m: json.dumps({**m, "report": {**m["report"], "events": [{"side": "X", "kind": "jump", "time_s": 1}]}}),
     422, "gait report schema"),
    (lambda m: json.dumps({**m, "report": {"subject": "A001"}}), 422, "trial"),
    (lambda m: json.dumps({k: v for k, v in m.items() if k != "report"}), 400, "report"),
    (lambda m: json.dumps({**m, "patient": {}}), 400, "patient.code"),
    (lambda m: json.dumps({**m, "surprise": 1}), 400, "unknown keys"),
    (lambda m: json.dumps({**m, "patient": {"code": "A001", "personal": {"shoe_size": "44"}}}), 400, "shoe_size"),
    (lambda m: json.dumps({**m, "patient": {"code": "A001", "personal": {"date_of_birth": "01/02/1950"}}}), 400,
     "ISO date"),
    (lambda m: json.dumps({**m, "patient": {"code": "A001", "sealed": {"alg": "X25519-HKDF-SHA256-A256GCM",
                                                                          "epk": "AAAA", "ct": "AAAA"}}}), 400, "sealed"),
    (lambda m: json.dumps({**m, "cycle_knee": {"L": {"mean": [1, 2], "sd": []}}}), 400, "cycle_knee"),
    (lambda m: json.dumps({**m, "visit": {"date": "yesterday"}}), 400, "ISO date"),
])
def test_corrupted_uploads_are_rejected_clearly(mworld, mutate, status, words) -> None:  # type: ignore[no-untyped-def]
    meta = {"patient": {"code": "A001"}, "report": synthetic_report("x", "A001", seed=3)}
    before = _count(mworld, Visit)
    r = mworld.client.post("/api/v1/visits", data={"metadata": mutate(meta)}, headers=mworld.h("dispA"))
    assert r.status_code == status, r.text
    assert words.lower() in r.json()["detail"].lower()
    assert _count(mworld, Visit) == before


def test_tampered_sealed_box_and_oversized_files(world) -> None:  # type: ignore[no-untyped-def]
    sealed = crypto.seal_for(world.svc.transport_public, {"name": "Eve"})
    ct = bytearray(crypto.b64d(sealed["ct"]))
    ct[-1] ^= 1
    meta = {"patient": {"code": "A001", "sealed": {**sealed, "ct": crypto.b64e(bytes(ct))}},
            "report": synthetic_report("x", "A001")}
    r = world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispA"))
    assert r.status_code == 400 and "authentication failed" in r.json()["detail"]
    meta["patient"] = {"code": "A001"}
    big = b"\0" * (world.svc.settings.max_artifact_bytes + 10)
    r = world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispA"),
                          files=[("files", ("big.c3d", big, "application/octet-stream"))])
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    huge = b"\0" * (world.svc.settings.max_upload_bytes + 10)
    r = world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispA"),
                          files=[("files", ("huge.c3d", huge, "application/octet-stream"))])
    assert r.status_code == 413 and "exceeds" in r.json()["detail"]
    r = world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispA"),
                          files=[("files", ("bad name?.txt", b"x", "text/plain"))])
    assert r.status_code == 400 and "file name" in r.json()["detail"]


def test_progress_series_and_artifact_download(world) -> None:  # type: ignore[no-untyped-def]
    speeds = [0.8, 0.95, 1.1]
    for k, sp in enumerate(speeds, start=1):
        rep = synthetic_report(f"A002-w{k}", "A002", seed=20 + k, speed_m_per_s=sp, step_l_m=0.45 + 0.05 * k,
                               step_r_m=0.6, knee_scale_l=0.7 + 0.1 * k)
        date = (dt.date(2026, 2, 1) + dt.timedelta(weeks=k)).isoformat()
        r = world.upload("dispA", "A002", rep, visit={"date": date, "label": f"week{k}"},
                         files=[("trial.c3d", f"C3D-{k}".encode())])
        assert r.status_code == 201
    pid = world.patients["A002"]
    series = world.client.get(f"/api/v1/patients/{pid}/progress", headers=world.h("docA")).json()["series"]
    assert [p["speed_m_per_s"] for p in series[-3:]] == speeds
    si = [p["step_length_si_pct"] for p in series[-3:]]
    assert all(a > b > 0 for a, b in itertools.pairwise(si))  # L step length catches up with R
    knee_l = [p["peak_swing_knee_L_deg"] for p in series[-3:]]
    assert knee_l[0] < knee_l[1] < knee_l[2] and 45 < knee_l[2] < 65
    visits = world.client.get(f"/api/v1/patients/{pid}/visits", headers=world.h("docA")).json()
    last = visits[-1]
    assert [a["name"] for a in last["artifacts"]] == ["trial.c3d"]
    dl = world.client.get(f"/api/v1/visits/{last['id']}/artifacts/trial.c3d", headers=world.h("docA"))
    assert dl.status_code == 200 and dl.content == b"C3D-3" and "attachment" in dl.headers["content-disposition"]
    assert world.client.get(f"/api/v1/visits/{last['id']}/artifacts/nope.bin", headers=world.h("docA")).status_code == 404
    detail = world.client.get(f"/api/v1/visits/{last['id']}", headers=world.h("docA")).json()
    assert detail["report"]["trial"] == "A002-w3" and detail["cycle_knee"]["L"]["n"] >= 2


def _raw_bytes(tmp: Path) -> bytes:
    return b"".join(p.read_bytes() for p in tmp.glob("server.db*"))


def test_personal_data_never_stored_in_clear(world) -> None:  # type: ignore[no-untyped-def]
    raw = _raw_bytes(world.tmp)
    assert len(raw) > 10_000
    for secret in (NAME, "Bertha Bramble", "MRN-A001", "1950-01-01", "notes about"):
        assert secret.encode() not in raw, secret
        assert secret.encode("utf-16-le") not in raw
    # The decrypted values come back through the API, so the check above is not vacuous.
    pid = world.patients["A001"]
    assert world.client.get(f"/api/v1/patients/{pid}", headers=world.h("admin")).json()["name"] == NAME


def test_key_rotation_rewraps_and_old_key_can_be_retired(world) -> None:  # type: ignore[no-untyped-def]
    key_file = world.svc.settings.key_file
    old_ring = crypto.Keyring.load(key_file)
    with world.svc.sessions() as s:
        p = s.get(Patient, world.patients["A001"])
        before = (p.personal, p.wrapped_key, p.key_version)
    out = world.svc.rotate_master_key()
    assert out["active"] == 2 and out["records"] == 3
    assert world.svc.retire_old_keys() == [1]
    with world.svc.sessions() as s:
        p = s.get(Patient, world.patients["A001"])
        after = (p.personal, p.wrapped_key, p.key_version)
    assert after[0] == before[0] and after[1] != before[1] and after[2] == 2
    # A fresh server with the rotated key file (version 2 only) still opens every record ...
    svc2 = Service(Settings(db_url=world.svc.settings.db_url, key_file=key_file, create_key=False))
    assert sorted(svc2.keyring.keys) == [2]
    with svc2.sessions() as s:
        assert svc2.personal(s.get(Patient, world.patients["A001"]))["name"] == NAME
    # ... while the retired key no longer opens them.
    with pytest.raises(crypto.CryptoError):
        crypto.open_record(old_ring, crypto.Envelope(*after), "x")
    with pytest.raises(crypto.CryptoError, match="version 2"):
        crypto.open_record(old_ring, crypto.Envelope(after[0], after[1], 2), p.pseudo_id)


def test_envelope_binds_record_and_detects_tampering(monkeypatch: pytest.MonkeyPatch) -> None:
    ring = crypto.Keyring.generate()
    env = crypto.seal_record(ring, {"name": NAME}, "rec-1")
    assert crypto.open_record(ring, env, "rec-1") == {"name": NAME}
    with pytest.raises(crypto.CryptoError, match="authentication failed"):
        crypto.open_record(ring, env, "rec-2")  # copied onto another record
    bad = bytearray(env.ciphertext)
    bad[20] ^= 0xFF
    with pytest.raises(crypto.CryptoError, match="authentication failed"):
        crypto.open_record(ring, crypto.Envelope(bytes(bad), env.wrapped_key, env.key_version), "rec-1")
    monkeypatch.setenv(crypto.MASTER_KEY_ENV, crypto.b64e(ring.keys[1]))
    assert crypto.open_record(crypto.Keyring.load(None), env, "rec-1") == {"name": NAME}
    monkeypatch.setenv(crypto.MASTER_KEY_ENV, "dG9vIHNob3J0")
    with pytest.raises(crypto.CryptoError, match="expected 32"):
        crypto.Keyring.load(None)


def test_migrations_match_models(tmp_path: Path) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext
    from kinegait.server.db import make_engine, migrate
    from kinegait.server.models import Base

    engine = make_engine(f"sqlite:///{tmp_path / 'm.db'}")
    migrate(engine)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diff == []


def test_openapi_spec_lists_the_api(world) -> None:  # type: ignore[no-untyped-def]
    spec = world.client.get("/openapi.json").json()
    for path in ("/api/v1/visits", "/api/v1/patients/{patient_id}/progress", "/api/v1/research/cohort"):
        assert path in spec["paths"]
    assert not any(p.startswith("/app") for p in spec["paths"])


def test_tls_with_self_signed_certificate(tmp_path: Path) -> None:
    import httpx
    from kg_server_helpers import ServerProcess, self_signed  # type: ignore[import-not-found]

    cert, key = self_signed(tmp_path)
    srv = ServerProcess(f"sqlite:///{tmp_path / 's.db'}", tmp_path / "k.key",
                        extra=["--tls-cert", str(cert), "--tls-key", str(key)])
    srv.start(verify=str(cert))
    try:
        r = httpx.get(srv.url + "/api/v1/health", verify=str(cert), timeout=5)
        assert r.status_code == 200 and r.json()["status"] == "ok"
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{srv.port}/api/v1/health", timeout=5)
        with pytest.raises(httpx.ConnectError):  # an unknown certificate is refused by default
            httpx.get(srv.url + "/api/v1/health", timeout=5)
    finally:
        srv.stop()


def test_revoked_api_key_is_refused(world) -> None:  # type: ignore[no-untyped-def]
    key = world.tokens["dispB"]
    assert world.client.get("/api/v1/me", headers=world.h("dispB")).json()["role"] == "dispatcher"
    world.svc.revoke_api_key(key.split("_")[1])
    r = world.upload("dispB", "B001", synthetic_report("B001-x", "B001"))
    assert r.status_code == 401 and "revoked" in r.json()["detail"]
    forged = key[:-2] + ("AA" if not key.endswith("AA") else "BB")
    r = world.client.get("/api/v1/me", headers={"Authorization": f"Bearer {forged}"})
    assert r.status_code == 401


def test_repeated_failed_logins_lock_the_username(world) -> None:  # type: ignore[no-untyped-def]
    from kg_server_helpers import PASSWORD  # type: ignore[import-not-found]

    bad = {"username": "docB", "password": "guess guess"}
    codes = [world.client.post("/api/v1/auth/token", json=bad).status_code for _ in range(6)]
    assert codes == [401] * 5 + [429]
    r = world.client.post("/api/v1/auth/token", json={"username": "docB", "password": PASSWORD})
    assert r.status_code == 429 and "too many" in r.json()["detail"]
    ok = world.client.post("/api/v1/auth/token", json={"username": "docA", "password": PASSWORD})
    assert ok.status_code == 200  # other accounts are not affected
