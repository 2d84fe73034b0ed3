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
