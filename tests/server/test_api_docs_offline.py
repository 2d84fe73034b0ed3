"""No page the server returns loads anything from another site.

FastAPI's /docs (Swagger UI) and /redoc load their script and styles from a CDN: a blank page on a
clinic network without internet, and a compromised CDN ran script in a page that holds an API
token. They are off by default (``Settings.api_docs``, ``serve --api-docs``); /openapi.json stays.
"""

from __future__ import annotations

import re
from html.parser import HTMLParser
from urllib.parse import urlsplit

from fastapi.testclient import TestClient
from kg_server_helpers import commands_app  # type: ignore[import-not-found]
from kinegait.server.app import create_app
from starlette.routing import Route

_URL_ATTRS = {"src", "href", "action", "srcset", "data", "poster", "formaction"}


class _Urls(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if name in _URL_ATTRS and value:
                self.urls.extend(v.strip().split(" ")[0] for v in value.split(",")) if name == "srcset" \
                    else self.urls.append(value.strip())


def external_urls(page: str) -> list[str]:
    """The URLs of a page (attributes, CSS ``url(...)``, quoted ``//`` URLs in script) that name
    another origin or a scheme other than a relative path or ``data:``."""
    p = _Urls()
    p.feed(page)
    urls = p.urls + re.findall(r"url\(\s*['\"]?([^'\")]+)", page) + re.findall(r"""["']((?:https?:)?//[^"'\s]+)""", page)
    return sorted({u for u in urls if urlsplit(u).netloc or urlsplit(u).scheme not in ("", "data")})


def html_pages(client: TestClient, ids: dict[str, int], cookie: dict[str, str]) -> dict[str, str]:
    """Every GET route of the app answering HTML, with its path parameters filled in, signed in or not."""
    pages = {}
    for route in client.app.routes:  # type: ignore[attr-defined]
        if not isinstance(route, Route) or "GET" not in (route.methods or ()):
            continue
        path = re.sub(r"\{(\w+)\}", lambda m: str(ids.get(m.group(1), 1)), route.path)
        for headers in ({}, cookie):
            r = client.get(path, headers=headers)
            if r.headers.get("content-type", "").startswith("text/html"):
                pages[f"{path} ({'signed in' if headers else 'anonymous'})"] = r.text
    return pages


def test_no_page_loads_from_another_site(world) -> None:  # type: ignore[no-untyped-def]
    ids = {"patient_id": world.patients["A001"], "visit_id": world.visits["A001"]}
    cookie = {"Cookie": f"kg_session={world.tokens['docA']}"}
    pages = html_pages(world.client, ids, cookie)
    # the viewer's pages were found (log-in, patient list, patient, visit)
    for path in ("/app/login", "/app/patients", f"/app/patients/{ids['patient_id']}", f"/app/visits/{ids['visit_id']}"):
        assert any(k.startswith(path + " ") for k in pages), (path, sorted(pages))
    bad = {k: external_urls(v) for k, v in pages.items() if external_urls(v)}
    assert not bad, bad
    assert world.client.get("/docs").status_code == 404
    assert world.client.get("/redoc").status_code == 404
    assert world.client.get("/docs/oauth2-redirect").status_code == 404
    spec = world.client.get("/openapi.json")
    assert spec.status_code == 200 and "/api/v1/visits" in spec.json()["paths"]


def test_the_check_finds_the_cdn_of_the_docs_when_asked_for(world) -> None:  # type: ignore[no-untyped-def]
    """With ``api_docs`` the pages are there (and load from the CDN, which the check above sees)."""
    world.svc.settings.api_docs = True
    try:
        client = TestClient(create_app(service=world.svc))
        pages = html_pages(client, {}, {})
    finally:
        world.svc.settings.api_docs = False
    assert "/docs (anonymous)" in pages and "/redoc (anonymous)" in pages
    assert any(urlsplit(u).netloc for u in external_urls(pages["/docs (anonymous)"]))
    assert external_urls('<a href="/app/patients">x</a><img src="data:image/png;base64,AA">') == []
    assert external_urls('<link href="//cdn.example/x.css">') == ["//cdn.example/x.css"]


def test_serve_api_docs_option(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import uvicorn
    from kinegait.stages.commands.serve import register
    from typer.testing import CliRunner

    app = commands_app(register)

    ran: list = []
    monkeypatch.setattr(uvicorn, "run", lambda a, **kw: ran.append(a))
    common = ["serve", "--db", f"sqlite:///{tmp_path / 's.db'}", "--key-file", str(tmp_path / "k.key")]
    for extra in ([], ["--api-docs"]):
        r = CliRunner().invoke(app, [*common, *extra])
        assert r.exit_code == 0, r.output
    paths = [{getattr(rt, "path", "") for rt in a.routes} for a in ran]
    assert "/docs" not in paths[0] and "/redoc" not in paths[0] and "/openapi.json" in paths[0]
    assert {"/docs", "/redoc", "/openapi.json"} <= paths[1]
