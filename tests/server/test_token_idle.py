"""A login token unused for ``token_idle_s`` (30 min) is refused and removed: a clinician's phone or
a ward PC left signed in stayed signed in for the token's whole lifetime (the security review)."""

from __future__ import annotations

import datetime as dt

from kinegait.server.models import Token, User
from sqlalchemy import select


def _age_tokens(world, minutes: float, username: str = "docA") -> None:  # type: ignore[no-untyped-def]
    with world.svc.sessions() as s:
        uid = s.scalar(select(User.id).where(User.username == username))
        for t in s.scalars(select(Token).where(Token.user_id == uid)):
            t.last_used_at = (t.last_used_at or t.created_at) - dt.timedelta(minutes=minutes)
        s.commit()


def test_an_idle_login_is_signed_out(world) -> None:  # type: ignore[no-untyped-def]
    h = world.h("docA")
    assert world.client.get("/api/v1/me", headers=h).status_code == 200
    _age_tokens(world, 29)  # used 29 minutes ago: still signed in, and the use renews it
    assert world.client.get("/api/v1/me", headers=h).status_code == 200
    _age_tokens(world, 31)
    r = world.client.get("/api/v1/me", headers=h)
    assert r.status_code == 401 and "signed out after 30 minutes without use" in r.json()["detail"], r.text
    assert world.client.get("/api/v1/me", headers=h).json()["detail"] == "invalid token (log in again)"  # removed
    r = world.client.get("/app/patients", headers={"Cookie": f"kg_session={world.tokens['docB']}"},
                         follow_redirects=False)
    assert r.status_code == 200  # other logins are not touched


def test_no_idle_timeout_when_switched_off(world) -> None:  # type: ignore[no-untyped-def]
    object.__setattr__(world.svc.settings, "token_idle_s", 0.0)
    _age_tokens(world, 600)
    assert world.client.get("/api/v1/me", headers=world.h("docA")).status_code == 200


def test_a_request_racing_a_log_out_is_no_server_error(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The second review: the time-of-use write was an ORM flush of the token read a moment before;
    a log-out in another tab in between made it fail with StaleDataError, a 500."""
    from fastapi.testclient import TestClient
    from kinegait.server import service as service_mod
    from kinegait.server.app import create_app

    c = TestClient(create_app(service=world.svc), raise_server_exceptions=False)
    tok = world.tokens["docA"]
    _age_tokens(world, 2)  # its time of use is due to be written
    real, fired = service_mod.utcnow, []

    def utcnow():  # type: ignore[no-untyped-def]
        if not fired:  # between reading the token and writing its time of use
            fired.append(1)
            assert c.post("/app/logout", headers={"Cookie": f"kg_session={tok}"},
                          follow_redirects=False).status_code == 303
        return real()

    monkeypatch.setattr(service_mod, "utcnow", utcnow)
    r = c.get("/api/v1/me", headers={"Authorization": f"Bearer {tok}"})
    assert fired and r.status_code in (200, 401), (r.status_code, r.text)
    monkeypatch.setattr(service_mod, "utcnow", real)
    assert c.get("/api/v1/me", headers={"Authorization": f"Bearer {tok}"}).status_code == 401  # logged out


def test_a_short_idle_timeout_keeps_an_active_user_signed_in(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The second review: with a timeout under a minute the time of use, kept to the minute, lagged:
    a user active every 20 s was signed out after 40 s ('after 0 minutes')."""
    from kinegait.server import service as service_mod

    object.__setattr__(world.svc.settings, "token_idle_s", 30.0)
    t0 = service_mod.utcnow()
    clock = [t0]
    monkeypatch.setattr(service_mod, "utcnow", lambda: clock[0])
    h = world.h("docA")
    _age_tokens(world, 0)
    with world.svc.sessions() as s:  # used just now
        for t in s.scalars(select(Token)):
            t.last_used_at = t0
        s.commit()
    for step in range(1, 7):  # a request every 20 s for 2 minutes
        clock[0] = t0 + dt.timedelta(seconds=20 * step)
        assert world.client.get("/api/v1/me", headers=h).status_code == 200, step
    clock[0] += dt.timedelta(seconds=45)
    r = world.client.get("/api/v1/me", headers=h)
    assert r.status_code == 401 and "signed out after 30 s without use" in r.json()["detail"], r.text
