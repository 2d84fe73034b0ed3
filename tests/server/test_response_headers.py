"""API answers are not cached by browsers; artifact downloads cannot run script on the server's origin;
the log-in page shows no text taken from its address."""

from __future__ import annotations


def test_api_answers_say_no_store(mworld) -> None:  # type: ignore[no-untyped-def]
    w = mworld
    for path in (f"/api/v1/patients/{w.patients['A001']}", f"/api/v1/visits/{w.visits['A001']}",
                 "/api/v1/patients", f"/api/v1/visits/{w.visits['A001']}/artifacts/report.html",
                 "/api/v1/patients/999999"):
        r = w.client.get(path, headers=w.h("docA"))
        assert r.status_code in (200, 404), (path, r.text)
        assert r.headers.get("cache-control") == "no-store", path
    # the viewer's own headers are unchanged
    assert w.client.get("/app/login").headers["cache-control"] == "no-store"


def test_artifact_download_is_sandboxed(mworld) -> None:  # type: ignore[no-untyped-def]
    w = mworld
    r = w.client.get(f"/api/v1/visits/{w.visits['A001']}/artifacts/report.html", headers=w.h("docA"))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert r.headers["content-security-policy"] == "sandbox"
    assert r.headers["content-disposition"].startswith("attachment")


def test_login_page_shows_no_text_from_the_address(mworld) -> None:  # type: ignore[no-untyped-def]
    r = mworld.client.get("/app/login", params={"error": "Your account is locked: call +1 555 0100"})
    assert r.status_code == 200 and "555 0100" not in r.text and 'id="login-error"' not in r.text
    r = mworld.client.post("/app/login", data={"username": "docA", "password": "wrong password"},
                           follow_redirects=False)
    assert r.status_code == 401 and "Wrong username or password." in r.text  # the form's own message stays
