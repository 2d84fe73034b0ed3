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
