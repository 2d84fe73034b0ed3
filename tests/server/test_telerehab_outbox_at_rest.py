"""No personal field is in clear in the dispatcher's outbox, and nothing queued is lost.

The outbox kept the name, date of birth, MRN and notes in clear (file mode 0600) until the
server's transport key was known, i.e. for as long as the server was down. Now a row holds them
sealed for the server (its key is asked for before the row is written) or, while the server does
not answer, sealed at rest with this machine's outbox key (outside the results folder); the
delivery seals them for the server then.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import httpx
import pytest
from kg_server_helpers import ServerProcess, commands_app  # type: ignore[import-not-found]
from kinegait.server import crypto
from kinegait.server.models import Patient
from kinegait.server.service import Service, Settings
from kinegait.stages.common.outbox import KEY_FILE_ENV, SCHEMA, Outbox
from kinegait.stages.dispatch.telerehab import API_KEY_ENV, URL_ENV, Sender, Telerehab
from test_telerehab import PERSONAL, _ctx, _gait, _receipt, _server_db  # type: ignore[import-not-found]


def _values(i: int) -> list[str]:
    """The personal values of trial ``i`` of test_telerehab's cohort."""
    return [f"{v} {i % 3}" if k != "date_of_birth" else v for k, v in PERSONAL.items()]


def _in_clear(folder: Path, values: list[str]) -> list[str]:
    """The values found in any outbox file (the database and a journal), as text or JSON-escaped."""
    raw = b"".join(p.read_bytes() for p in folder.glob("telerehab-outbox.sqlite*"))
    forms = {v: [v, json.dumps(v)[1:-1]] + [w for w in v.split() if len(w) >= 6] for v in values}
    return [v for v, fs in forms.items() if any(f.encode() in raw for f in fs)]


@pytest.mark.slow
def test_queued_while_the_server_is_down_sealed_at_rest_then_delivered(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, _outbox_key_file: Path) -> None:
    from kinegait.stages.commands.dispatch import register
    from typer.testing import CliRunner

    db, key, api_key = _server_db(tmp_path)
    srv = ServerProcess(db, key)
    monkeypatch.setenv(API_KEY_ENV, api_key)
    monkeypatch.delenv(URL_ENV, raising=False)
    out = tmp_path / "out"
    stage = Telerehab({"server_url": srv.url, "max_wait_s": 0.5, "attempts": 1})
    for i in range(2): # the server is down: both queued
        assert stage.run(_ctx(i, out), gait=_gait(i), files=_receipt(i, out))["receipt"].queued == 1
    values = _values(0) + _values(1)
    assert _in_clear(out, values) == []
    box = Outbox(out / "telerehab-outbox.sqlite")
    items = box.items("pending")
    assert len(items) == 2 and all(it.personal_at_rest and not it.personal_sealed for it in items)
    assert sorted(box.personal_fields(it)["name"] for it in items) == ["Harriet Quimby 0", "Harriet Quimby 1"]
   # the key is outside the results folder, owner-only
    assert _outbox_key_file.is_file() and (_outbox_key_file.stat().st_mode & 0o777) == 0o600
    assert not list(out.rglob("*.key"))

    app = commands_app(register)

    srv.start()
    try:
        res = CliRunner().invoke(app, ["dispatch", "flush", str(out), "--max-time-s", "30"])
        assert res.exit_code == 0 and "sent 2, still queued 0" in res.output, res.output
    finally:
        srv.stop()
    svc = Service(Settings(db_url=db, key_file=key, create_key=False))
    try:
        with svc.sessions() as s:
            names = sorted(svc.personal(p)["name"] for p in s.query(Patient))
    finally:
        svc.engine.dispose()
    assert names == ["Harriet Quimby 0", "Harriet Quimby 1"] # delivered whole, sealed for the server
    assert _in_clear(out, values) == []


def test_sealed_for_the_server_before_the_row_is_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A server that gives its transport key but fails the upload (503): the queued row holds the
    fields sealed for it, never at rest or in clear."""
    priv, pub = crypto.transport_keypair()

    def handler(req: httpx.Request) -> httpx.Response:
        if req.url.path == "/api/v1/transport-key":
            return httpx.Response(200, json={"alg": crypto.SEAL_ALG, "public_key": crypto.b64e(pub),
                                             "kid": crypto.key_id(pub)})
        return httpx.Response(503, json={"detail": "down for maintenance"})

    real = httpx.Client
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: real(transport=httpx.MockTransport(handler)))
    monkeypatch.setenv(URL_ENV, "http://127.0.0.1:9")
    monkeypatch.setenv(API_KEY_ENV, "kgk_abc_secret")
    out = tmp_path / "out"
    got = Telerehab({"attempts": 1, "max_wait_s": 0.2}).run(_ctx(0, out), gait=_gait(0), files=_receipt(0, out))
    assert got["receipt"].queued == 1
    (item,) = Outbox(out / "telerehab-outbox.sqlite").items("pending")
    assert item.personal_sealed and not item.personal_at_rest
    assert crypto.open_sealed(priv, item.personal)["name"] == "Harriet Quimby 0" # type: ignore[arg-type]
    assert item.personal["bind"] == {"patient.code": item.metadata["patient"]["code"]} # type: ignore[index]
   # and a copy at rest until it is sent (sealed again if the server replaces its transport key)
    assert Outbox(out / "telerehab-outbox.sqlite").rest_fields(item)["name"] == "Harriet Quimby 0" # type: ignore[index]
    assert _in_clear(out, _values(0)) == []


def test_an_outbox_of_the_last_version_is_sealed_when_opened(tmp_path: Path) -> None:
    path = tmp_path / "telerehab-outbox.sqlite"
    db = sqlite3.connect(path)
    db.executescript(SCHEMA)
    db.execute("INSERT INTO items (key, trial, created_at, metadata, personal, personal_sealed) VALUES "
               "('k1', 't1', 0, '{}', ?, 0)", (json.dumps({"name": "Harriet Quimby", "mrn": "MRN-777"}),))
    db.commit()
    db.close()
    assert _in_clear(tmp_path, ["Harriet Quimby"]) == ["Harriet Quimby"]
    box = Outbox(path)
    assert _in_clear(tmp_path, ["Harriet Quimby", "MRN-777"]) == []
    (item,) = box.items()
    assert item.personal_at_rest and box.personal_fields(item) == {"name": "Harriet Quimby", "mrn": "MRN-777"}


def test_without_its_key_a_row_stays_queued_with_the_reason(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    box = Outbox(tmp_path / "o.sqlite")
    for k in ("k1", "k2"):
        box.enqueue(k, "t1", "", {"patient": {"code": "P1"}}, {"name": f"Name of {k}"}, False, [])
   # a row's sealed fields copied onto another row do not open
    with box._db() as c:
        c.execute("UPDATE items SET personal = (SELECT personal FROM items WHERE key = 'k1') WHERE key = 'k2'")
    with pytest.raises(Exception, match="do not authenticate"):
        box.personal_fields(box.get("k2")) # type: ignore[arg-type]
   # another machine (or account) without the key: nothing is sent, nothing lost, the reason says what to do
    monkeypatch.setenv(KEY_FILE_ENV, str(tmp_path / "elsewhere" / "outbox.key"))
    other = Outbox(tmp_path / "o.sqlite")
    sender = Sender("http://127.0.0.1:9", "kgk_abc_secret", outbox=other)
    try:
        got = other.deliver("k1", sender, attempts=3, base_s=0.0, cap_s=0.0, deadline=1e18)
    finally:
        sender.close()
    assert got.state == "pending" and got.attempts == 1
    assert "outbox key not found" in got.last_error and KEY_FILE_ENV in got.last_error
    assert not (tmp_path / "elsewhere" / "outbox.key").exists() # opening never makes a new key
