"""The viewer's address printed by `kinegait serve` (/app) leads to the log-in form or the patient list
(it was a 404)."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize("path", ["/app", "/app/"])
def test_app_home_redirects(mworld, path) -> None:  # type: ignore[no-untyped-def]
    r = mworld.client.get(path, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/app/login"
    r = mworld.client.get(path)  # followed: the log-in form
    assert r.status_code == 200 and 'id="login"' in r.text
    cookie = {"Cookie": f"kg_session={mworld.tokens['docA']}"}
    r = mworld.client.get(path, headers=cookie, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/app/patients"
    r = mworld.client.get(r.headers["location"], headers=cookie, follow_redirects=False)
    assert r.status_code == 200 and 'id="patient-list"' in r.text
