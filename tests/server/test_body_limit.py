"""The request body limit (``Settings.max_upload_bytes``) holds for bodies without a
Content-Length (chunked transfer encoding), before credentials are checked."""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest

LIMIT = 2_000_000  # make_world's max_upload_bytes


def _chunks(head: bytes, n_bytes: int, tail: bytes, seen: list[int]) -> Iterator[bytes]:
    yield head
    block = b"x" * 65536
    for _ in range(n_bytes // len(block)):
        seen[0] += len(block)
        yield block
    yield tail


@pytest.mark.parametrize("path", ["/api/v1/auth/token", "/api/v1/visits"])
def test_chunked_body_over_the_limit_is_refused(world, path) -> None:  # type: ignore[no-untyped-def]
    assert world.svc.settings.max_upload_bytes == LIMIT
    seen = [0]
    if path.endswith("token"):
        body = _chunks(b'{"username": "admin", "password": "', 3 * LIMIT, b'"}', seen)
        headers = {"content-type": "application/json"}
    else:  # an upload without credentials: refused for its size before it is parsed
        boundary = "kgboundary"
        head = (f'--{boundary}\r\nContent-Disposition: form-data; name="files"; filename="big.c3d"\r\n'
                "Content-Type: application/octet-stream\r\n\r\n").encode()
        body = _chunks(head, 3 * LIMIT, f"\r\n--{boundary}--\r\n".encode(), seen)
        headers = {"content-type": f"multipart/form-data; boundary={boundary}"}
    r = world.client.post(path, content=body, headers=headers)
    assert r.status_code == 413, r.text
    assert f"exceeds the limit of {LIMIT} bytes" in r.json()["detail"]
    assert "content-length" not in {k.lower() for k in r.request.headers}  # it was sent chunked
    # (TestClient reads the whole body before the app runs: that the server stops reading is
    # tested on the middleware itself below)


def test_body_limit_stops_reading_a_chunked_body() -> None:
    """The middleware takes no message after the one that crosses the limit, and answers 413."""
    import asyncio

    from kinegait.server.app import BodyLimit

    pulled = [0]

    async def receive() -> dict:
        pulled[0] += 1
        return {"type": "http.request", "body": b"x" * 1000, "more_body": pulled[0] < 100}  # 100 kB

    async def app(scope, receive, send) -> None:  # type: ignore[no-untyped-def]
        while (await receive()).get("more_body"):  # a handler reading its body to the end
            pass

    sent: list[dict] = []

    async def send(message: dict) -> None:
        sent.append(message)

    scope = {"type": "http", "method": "POST", "path": "/", "headers": [(b"content-type", b"application/json")]}
    asyncio.run(BodyLimit(app, 5000)(scope, receive, send))
    assert pulled[0] == 6  # 6000 bytes > 5000: the 6th message, then no more
    assert sent[0]["type"] == "http.response.start" and sent[0]["status"] == 413


def test_chunked_body_within_the_limit_is_served(world) -> None:  # type: ignore[no-untyped-def]
    body = json.dumps({"username": "docA", "password": "correct horse battery"}).encode()
    r = world.client.post("/api/v1/auth/token", content=iter([body[:10], body[10:]]),
                          headers={"content-type": "application/json"})
    assert r.status_code == 200, r.text


def test_report_over_one_mebibyte_within_the_limit_is_accepted(world) -> None:  # type: ignore[no-untyped-def]
    from kinegait.server.demo import synthetic_report

    rep = synthetic_report("long-v1", "A061", seed=61)
    n = 40_000  # a long recording's knee angle: the metadata field is about 1.5 MB
    rep["knee_angle"] = {"time_s": [i / 30 for i in range(n)], "L": [10.123456] * n, "R": [11.654321] * n}
    meta = json.dumps({"patient": {"code": "A061"}, "report": rep})
    assert 1024 * 1024 < len(meta) < LIMIT
    for files in (None, [("files", ("notes.txt", b"x", "text/plain"))]):  # url-encoded and multipart
        r = world.client.post("/api/v1/visits", data={"metadata": meta}, files=files, headers=world.h("dispA"))
        assert r.status_code in (200, 201), r.text
