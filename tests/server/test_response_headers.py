"""API answers are not cached by browsers; artifact downloads cannot run script on the server's origin."""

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
