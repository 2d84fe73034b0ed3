"""Authorisation matrix: every endpoint x every role x own/other clinic/patient -> allow or deny.

Actors: admin; docA (clinician of clinic A); docB (clinician of clinic B); docB2 (clinic B, with
patient A002 of clinic A assigned); patA1 (the patient account of A001); research (researcher);
dispA/dispB (dispatcher API keys of clinics A/B); anon (no credentials).
Deny means 401 (no credentials), 403 (role never allowed) or 404 (record outside the actor's reach,
answered like a missing record so that ids of other clinics are not revealed).
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable
from typing import Any

import pytest
from kinegait.server.demo import synthetic_report

ACTORS = ["admin", "docA", "docB", "docB2", "patA1", "research", "dispA", "dispB", "anon"]
PEOPLE = {"admin", "docA", "docB", "docB2", "patA1"}
VISIBLE = {"admin": {"A001", "A002", "B001"}, "docA": {"A001", "A002"}, "docB": {"B001"},
           "docB2": {"B001", "A002"}, "patA1": {"A001"}}
TARGETS = ["A001", "A002", "B001"]
_counter = itertools.count()


def record_rule(actor: str, target: str, write: bool = False) -> int:
    if actor == "anon":
        return 401
    if actor not in PEOPLE or (write and actor == "patA1"):
        return 403
    return 200 if target in VISIBLE[actor] else 404


def role_rule(allowed: set[str], ok: int = 200) -> Callable[[str], int]:
    return lambda actor: 401 if actor == "anon" else (ok if actor in allowed else 403)


def _upload_body() -> dict[str, Any]:
    n = next(_counter)
    meta = {"patient": {"code": f"N{n:04d}", "personal": {"name": f"New Person {n}"}},
            "report": synthetic_report(f"new-{n}", f"N{n:04d}", seed=100 + n)}
    return {"data": {"metadata": json.dumps(meta)}}


CASES: list[tuple[str, str, str, str | None, Callable[[], dict[str, Any]] | None, int]] = []


def _add(method: str, path: str, rule: Callable[..., int], per_target: bool, body=None, write=False):  # type: ignore[no-untyped-def]
    for actor in ACTORS:
        if per_target:
            for t in TARGETS:
                CASES.append((method, path, actor, t, body, rule(actor, t, write)))
        else:
            CASES.append((method, path, actor, None, body, rule(actor)))


_add("GET", "/api/v1/health", lambda a: 200, False)
_add("GET", "/api/v1/transport-key", lambda a: 200, False)
_add("GET", "/api/v1/me", lambda a: 401 if a == "anon" else 200, False)
_add("GET", "/api/v1/patients", role_rule(PEOPLE), False)
_add("GET", "/api/v1/patients/{pid}", record_rule, True)
_add("PATCH", "/api/v1/patients/{pid}", record_rule, True, body=lambda: {"json": {"notes": "seen today"}},
     write=True)
_add("GET", "/api/v1/patients/{pid}/visits", record_rule, True)
_add("GET", "/api/v1/patients/{pid}/progress", record_rule, True)
_add("GET", "/api/v1/visits/{vid}", record_rule, True)
_add("GET", "/api/v1/visits/{vid}/artifacts/report.html", record_rule, True)
_add("POST", "/api/v1/visits", role_rule({"dispA", "dispB"}, 201), False, body=_upload_body)
_add("GET", "/api/v1/research/cohort", role_rule({"research", "admin"}), False)
_add("GET", "/api/v1/research/export", role_rule({"research", "admin"}), False)
_add("POST", "/api/v1/admin/clinics", role_rule({"admin"}, 201), False,
     body=lambda: {"json": {"name": f"Clinic {next(_counter)}"}})
_add("POST", "/api/v1/admin/users", role_rule({"admin"}, 201), False,
     body=lambda: {"json": {"username": f"u{next(_counter)}", "password": "long enough pw", "role": "researcher"}})
_add("POST", "/api/v1/admin/api-keys", role_rule({"admin"}, 201), False, body=lambda: {"json": {"clinic": "Clinic A"}})
_add("POST", "/api/v1/admin/assignments", role_rule({"admin"}, 201), False,
     body=lambda: {"json": {"username": "docB", "patient_id": 999999}})
_add("GET", "/api/v1/admin/audit", role_rule({"admin"}), False)


def _id(case: tuple) -> str:  # type: ignore[type-arg]
    method, path, actor, target, _b, exp = case
    return f"{method} {path} {actor}{'/' + target if target else ''} -> {exp}"


@pytest.mark.parametrize("case", CASES, ids=[_id(c) for c in CASES])
def test_matrix(mworld, case) -> None:  # type: ignore[no-untyped-def]
    method, path, actor, target, body, expected = case
    if target is not None:
        path = path.format(pid=mworld.patients[target], vid=mworld.visits[target])
    kwargs = body() if body else {}
    headers = mworld.h(actor) if actor != "anon" else {}
    r = mworld.client.request(method, path, headers=headers, **kwargs)
    if path.endswith("/assignments") and expected == 201:
        expected = 404  # the admin is allowed; the patient id used does not exist
    assert r.status_code == expected, f"{method} {path} as {actor}: {r.status_code} {r.text[:200]}"
    assert "detail" in r.json() if r.status_code >= 400 else True


def test_patient_lists_match_visibility(mworld) -> None:  # type: ignore[no-untyped-def]
    originals = {mworld.patients[c]: c for c in TARGETS}
    for actor, visible in VISIBLE.items():
        r = mworld.client.get("/api/v1/patients", headers=mworld.h(actor))
        assert r.status_code == 200
        got = {originals[p["id"]] for p in r.json() if p["id"] in originals}
        assert got == visible, actor


def test_research_outputs_are_pseudonymous(mworld) -> None:  # type: ignore[no-untyped-def]
    r = mworld.client.get("/api/v1/research/export", headers=mworld.h("research"))
    assert r.status_code == 200
    text = r.text
    for code, name in (("A001", "Alice"), ("B001", "Bertha")):
        assert code not in text and name not in text and "MRN-" not in text
    rows = r.json()["rows"]
    assert rows and all(set(row) >= {"pseudo_id", "day", "speed_m_per_s"} for row in rows)
    assert all("date" not in k for row in rows for k in row)
    cohort = mworld.client.get("/api/v1/research/cohort", headers=mworld.h("research")).json()
    assert any(g["visits"] >= 3 for g in cohort["groups"])


def test_expired_token_is_rejected(mworld) -> None:  # type: ignore[no-untyped-def]
    import datetime as dt
    import hashlib

    from kinegait.server.models import Token

    tok = mworld.client.post("/api/v1/auth/token", json={"username": "docA", "password": "correct horse battery"}
                             ).json()["access_token"]
    assert mworld.client.get("/api/v1/me", headers={"Authorization": f"Bearer {tok}"}).status_code == 200
    with mworld.svc.sessions() as s:
        row = s.query(Token).filter_by(token_hash=hashlib.sha256(tok.encode()).hexdigest()).one()
        row.expires_at = dt.datetime(2000, 1, 1)
        s.commit()
    r = mworld.client.get("/api/v1/me", headers={"Authorization": f"Bearer {tok}"})
    assert r.status_code == 401 and "expired" in r.json()["detail"]
    bad = mworld.client.post("/api/v1/auth/token", json={"username": "docA", "password": "wrong password"})
    assert bad.status_code == 401


def test_cookie_is_not_accepted_for_writes(mworld) -> None:  # type: ignore[no-untyped-def]
    c = mworld.client
    c.cookies.set("kg_session", mworld.tokens["admin"])
    try:
        assert c.get("/api/v1/me").status_code == 200
        assert c.post("/api/v1/admin/clinics", json={"name": "Via cookie"}).status_code == 401
    finally:
        c.cookies.clear()


def test_audit_log_records_personal_data_access(mworld) -> None:  # type: ignore[no-untyped-def]
    pid = mworld.patients["A001"]
    mworld.client.get(f"/api/v1/patients/{pid}", headers=mworld.h("docA"))
    log = mworld.client.get(f"/api/v1/admin/audit?patient_id={pid}", headers=mworld.h("admin")).json()
    actions = {(e["actor"], e["action"]) for e in log}
    assert ("user:docA", "patient.read") in actions
    assert any(a == "patient.create" for _, a in actions)
    assert any(a == "visit.upload" for _, a in actions)


# ------------------------------------------------------------------------------ viewer pages (cookie)
def _page_rule(actor: str, target: str | None) -> int:
    if actor in ("anon", "dispA", "dispB"):
        return 303  # to the log-in form (API keys are not viewer sessions)
    if actor == "research":
        return 403
    if target is None:
        return 200
    return 200 if target in VISIBLE[actor] else 404


PAGE_CASES = [(path, actor, target) for path in ("/app/patients/{pid}", "/app/visits/{vid}") for actor in ACTORS
              for target in TARGETS] + [("/app/patients", actor, None) for actor in ACTORS]


@pytest.mark.parametrize(("path", "actor", "target"), PAGE_CASES,
                         ids=[f"{p} {a}{'/' + t if t else ''}" for p, a, t in PAGE_CASES])
def test_viewer_matrix(mworld, path, actor, target) -> None:  # type: ignore[no-untyped-def]
    if target is not None:
        path = path.format(pid=mworld.patients[target], vid=mworld.visits[target])
    headers = {"Cookie": f"kg_session={mworld.tokens[actor]}"} if actor != "anon" else {}
    r = mworld.client.get(path, headers=headers, follow_redirects=False)
    expected = _page_rule(actor, target)
    assert r.status_code == expected, f"{path} as {actor}: {r.status_code}"
    if expected == 303:
        assert r.headers["location"].startswith("/app/login")
    if expected == 404:
        # Nothing of the other clinic's patient leaks into the page.
        assert "Bertha" not in r.text and "Alice" not in r.text and "Arthur" not in r.text
