"""The viewer's forms refuse a POST from another site (login CSRF: a page elsewhere logging the
browser in to the sender's account, or out), found by the security review."""

from __future__ import annotations

import pytest
from kg_server_helpers import PASSWORD
from kinegait.server.viewer import same_origin


@pytest.mark.parametrize("origin", ["https://evil.example", "null", "http://testserver.evil.example"])
def test_login_and_logout_from_another_site_are_refused(world, origin: str) -> None:  # type: ignore[no-untyped-def]
    c = world.client
    r = c.post("/app/login", data={"username": "docA", "password": PASSWORD}, headers={"Origin": origin},
               follow_redirects=False)
    assert r.status_code == 403 and 'id="cross-site"' in r.text, r.status_code
    assert "kg_session" not in r.headers.get("set-cookie", "")
    cookie = {"Cookie": f"kg_session={world.tokens['docA']}"}
    r = c.post("/app/logout", headers={**cookie, "Origin": origin}, follow_redirects=False)
    assert r.status_code == 403
    r = c.get("/app/patients", headers=cookie, follow_redirects=False)
    assert r.status_code == 200  # still logged in


def test_the_viewers_own_forms_and_plain_clients_are_served(world) -> None:  # type: ignore[no-untyped-def]
    c = world.client
    for headers in ({"Origin": "http://testserver"}, {}):  # TestClient's Host is 'testserver'
        r = c.post("/app/login", data={"username": "docA", "password": PASSWORD}, headers=headers,
                   follow_redirects=False)
        assert r.status_code == 303 and "kg_session=" in r.headers["set-cookie"], r.status_code
    assert same_origin("https://gait.example.org:8443", "gait.example.org:8443")
    # behind a reverse proxy that forwards the browser's host in X-Forwarded-Host (Host: the upstream)
    r = c.post("/app/login", data={"username": "docA", "password": PASSWORD}, follow_redirects=False,
               headers={"Origin": "https://gait.example.org", "X-Forwarded-Host": "gait.example.org"})
    assert r.status_code == 303, r.status_code
    assert not same_origin("https://evil.example", "127.0.0.1:8765", "gait.example.org")
    # a proxy that drops or rewrites the port (nginx's Host $host): host names are compared
    assert same_origin("https://gait.example.org:8443", "gait.example.org")
    assert same_origin("https://gait.example.org", "gait.example.org:443")


@pytest.mark.parametrize(("site", "ok"), [("same-origin", True), ("none", True), ("cross-site", False),
                                          ("same-site", False)])
def test_the_browsers_own_fetch_site_decides(world, site: str, ok: bool) -> None:  # type: ignore[no-untyped-def]
    """The second review: under Referrer-Policy: no-referrer a browser's same-origin form POST
    carries Origin: null (refused), and behind a proxy Host may be the upstream's; Sec-Fetch-Site,
    which every current browser sends, says where the form came from."""
    r = world.client.post("/app/login", data={"username": "docA", "password": PASSWORD}, follow_redirects=False,
                          headers={"Origin": "null" if ok else "http://testserver", "Sec-Fetch-Site": site})
    assert (r.status_code == 303) == ok, (site, r.status_code)
