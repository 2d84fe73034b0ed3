"""A queued row whose box was sealed for a transport key the server replaced (its grace over) is
sealed again for the current key from the copy the outbox keeps at rest, and sent; it was rejected,
the visit with it, and its personal fields survived only in the box no key opened any more."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from kg_server_helpers import report_meta  # type: ignore[import-not-found]
from kinegait.server import crypto
from kinegait.server.app import create_app
from kinegait.stages.common.outbox import Outbox
from kinegait.stages.dispatch.telerehab import Sender


def _name(world, pid: int) -> str:  # type: ignore[no-untyped-def]
    return world.client.get(f"/api/v1/patients/{pid}", headers=world.h("docA")).json()["name"]


def test_a_row_sealed_for_a_replaced_key_is_sealed_again_and_sent(world, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    client = TestClient(create_app(service=world.svc))
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: client)
    box = Outbox(tmp_path / "o.sqlite")
    old_pub = world.svc.transport_public
    # as the dispatcher queues it: sealed for the server, with the copy at rest
    box.enqueue("k-old", "t1", "", report_meta("A720", 1), crypto.seal_for(old_pub, {"name": "Queued Quentin"}, code="A720"),
                True, [], clear_fields={"name": "Queued Quentin"})
    assert box.rest_fields(box.get("k-old")) == {"name": "Queued Quentin"}  # type: ignore[arg-type]
    # sealed at rest, then sealed for the key a long-lived sender (a flush) fetched before the rotation
    box.enqueue("k-rest", "t2", "", report_meta("A721", 2), {"name": "Resting Rosa"}, False, [])
    sender = Sender("http://127.0.0.1:8765", world.tokens["dispA"], outbox=box)
    assert sender.transport_key() == old_pub
    new_kid = world.svc.rotate_transport_key(grace_s=0)["kid"]
    for key in ("k-old", "k-rest"):
        got = box.deliver(key, sender, attempts=1, base_s=0, cap_s=0, deadline=1e18)
        assert got.state == "sent", got.last_error
        assert got.personal is None and got.personal_rest is None  # wiped once delivered
    assert crypto.key_id(crypto.b64d(sender.transport_key())) == new_kid
    names = {_name(world, box.get(k).response["patient_id"]) for k in ("k-old", "k-rest")}  # type: ignore[union-attr]
    assert names == {"Queued Quentin", "Resting Rosa"}
    assert box.counts()["rejected"] == 0


def test_a_row_without_the_copy_stays_queued_and_says_why(world, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    client = TestClient(create_app(service=world.svc))
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: client)
    box = Outbox(tmp_path / "o.sqlite")
    sealed = crypto.seal_for(world.svc.transport_public, {"name": "Legacy Lou"}, code="A722")
    box.enqueue("k-legacy", "t3", "", report_meta("A722", 3), sealed, True, [])  # a dispatcher before the copy
    world.svc.rotate_transport_key(grace_s=0)
    got = box.deliver("k-legacy", Sender("http://127.0.0.1:8765", world.tokens["dispA"], outbox=box),
                      attempts=3, base_s=0, cap_s=0, deadline=1e18)
    assert got.state == "pending" and got.attempts == 1  # held: not rejected, not retried now
    assert "stays queued, not rejected" in got.last_error and "k-legacy" in got.last_error
    assert got.personal == sealed  # nothing lost


def test_a_pinned_key_that_was_replaced_holds_the_row(world, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    client = TestClient(create_app(service=world.svc))
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: client)
    box = Outbox(tmp_path / "o.sqlite")
    pinned = world.svc.transport_public
    box.enqueue("k-pin", "t4", "", report_meta("A723", 4), {"name": "Pinned Pia"}, False, [])
    world.svc.rotate_transport_key(grace_s=0)
    got = box.deliver("k-pin", Sender("http://127.0.0.1:8765", world.tokens["dispA"], outbox=box, public_key=pinned),
                      attempts=3, base_s=0, cap_s=0, deadline=1e18)
    assert got.state == "pending" and "KINEGAIT_TELEREHAB_PUBLIC_KEY" in got.last_error
    assert box.rest_fields(got) == {"name": "Pinned Pia"}  # the copy at rest is kept


def test_an_outbox_without_the_copy_column_is_upgraded(tmp_path: Path) -> None:
    path = tmp_path / "o.sqlite"
    db = sqlite3.connect(path)
    db.executescript("CREATE TABLE items (key TEXT PRIMARY KEY, trial TEXT NOT NULL, server_url TEXT NOT NULL "
                     "DEFAULT '', created_at REAL NOT NULL, state TEXT NOT NULL DEFAULT 'pending', attempts INTEGER "
                     "NOT NULL DEFAULT 0, next_attempt_at REAL NOT NULL DEFAULT 0, lease_until REAL NOT NULL DEFAULT 0, "
                     "last_error TEXT NOT NULL DEFAULT '', metadata TEXT NOT NULL, personal TEXT, personal_sealed "
                     "INTEGER NOT NULL DEFAULT 0, sent_at REAL, response TEXT);")
    db.execute("INSERT INTO items (key, trial, created_at, metadata, personal, personal_sealed) VALUES "
               "('k1', 't1', 0, '{}', '{\"alg\": \"x\"}', 1)")
    db.commit()
    db.close()
    (item,) = Outbox(path).items()
    assert item.personal_sealed and item.personal_rest is None
