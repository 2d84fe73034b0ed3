"""The audit log also records the research reads (pseudonymous visit data) and the grants of
access to personal data (accounts, API keys, assignments), by whom."""

from __future__ import annotations


def _audit(w) -> list[dict]:  # type: ignore[no-untyped-def]
    return w.client.get("/api/v1/admin/audit?limit=10000", headers=w.h("admin")).json()


def test_research_reads_are_recorded(world) -> None:  # type: ignore[no-untyped-def]
    for path in ("/api/v1/research/export", "/api/v1/research/cohort"):
        assert world.client.get(path, headers=world.h("research")).status_code == 200
    got = {(a["action"], a["actor"]) for a in _audit(world)}
    assert {("research.export", "user:research"), ("research.cohort", "user:research")} <= got


def test_grants_of_access_are_recorded(world) -> None:  # type: ignore[no-untyped-def]
    pid = world.patients["B001"]
    h = world.h("admin")
    assert world.client.post("/api/v1/admin/users", json={"username": "docC", "password": "long enough pw",
                                                          "role": "clinician", "clinic": "Clinic A"},
                             headers=h).status_code == 201
    assert world.client.post("/api/v1/admin/assignments", json={"username": "docC", "patient_id": pid},
                             headers=h).status_code == 201
    r = world.client.post("/api/v1/admin/api-keys", json={"clinic": "Clinic B", "name": "lab pc"}, headers=h)
    assert r.status_code == 201
    secret = r.json()["api_key"].split("_", 2)[2]
    entries = _audit(world)
    mine = {a["action"]: a for a in entries if a["actor"] == "user:admin" and a["action"].startswith("admin.")}
    assert mine["admin.user.create"]["detail"] == "clinician docC, clinic Clinic A"
    assert mine["admin.assign"]["patient_id"] == pid and "docC" in mine["admin.assign"]["detail"]
    assert "Clinic B" in mine["admin.apikey.create"]["detail"]
    assert all(secret not in a["detail"] for a in entries)  # the key itself is never logged
    # The administration commands (Service calls without an HTTP caller) are recorded as 'system'.
    world.svc.assign("docB", world.patients["A001"])
    assert any(a["action"] == "admin.assign" and a["actor"] == "system" for a in _audit(world))


def test_refused_log_ins_are_recorded_and_expired_tokens_purged(world) -> None:  # type: ignore[no-untyped-def]
    """The security review: failed log-ins left no trace (password guessing was invisible), and
    expired tokens were never removed."""
    import datetime as dt

    from kg_server_helpers import PASSWORD
    from kinegait.server.models import Token
    from sqlalchemy import select

    for name in ("docA", "nobody"):
        r = world.client.post("/api/v1/auth/token", json={"username": name, "password": "wrong password"})
        assert r.status_code == 401
    failed = [a for a in _audit(world) if a["action"] == "auth.login_failed"]
    assert {"username 'docA'", "username 'nobody'"} <= {a["detail"] for a in failed}
    assert all(a["actor"] == "anonymous" and "wrong password" not in a["detail"] for a in failed)
    from kinegait.server.models import AuditLog

    with world.svc.sessions() as s:  # where the guesses came from (the API's audit rows leave it out)
        clients = {r.client for r in s.scalars(select(AuditLog).where(AuditLog.action == "auth.login_failed"))}
    assert clients == {"testclient"}
    # the failure that locks a username is recorded as such, the refused tries after it are not
    n = len(_audit(world))
    codes = [world.client.post("/api/v1/auth/token", json={"username": "docB", "password": "wrong"}).status_code
             for _ in range(world.svc.settings.login_max_failures + 3)]
    assert codes.count(429) == 3
    mine = [a["action"] for a in _audit(world)[: len(_audit(world)) - n] if "docB" in a["detail"]]
    assert sorted(mine) == ["auth.login_failed"] * (world.svc.settings.login_max_failures - 1) + ["auth.login_locked"]
    with world.svc.sessions() as s:
        old = s.scalars(select(Token)).first()
        old.expires_at = dt.datetime(2000, 1, 1)
        s.commit()
        old_id = old.id
    assert world.client.post("/api/v1/auth/token", json={"username": "docA", "password": PASSWORD}).status_code == 200
    with world.svc.sessions() as s:
        assert s.get(Token, old_id) is None
        assert s.scalars(select(Token)).first() is not None
