"""A row held for a reason of its own (its box is for a transport key the server replaced and it has
no copy at rest) no longer stops a flush pass: the rows behind it are sent (review 3, item 1)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from kg_server_helpers import report_meta  # type: ignore[import-not-found]
from kinegait.server import crypto
from kinegait.server.app import create_app
from kinegait.stages.common.outbox import Outbox
from kinegait.stages.dispatch.telerehab import Sender


def test_a_held_legacy_row_does_not_stop_the_rows_behind_it(world, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    client = TestClient(create_app(service=world.svc))
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: client)
    box = Outbox(tmp_path / "o.sqlite")
    legacy = crypto.seal_for(world.svc.transport_public, {"name": "Legacy Lou"}, code="A800")
    box.enqueue("k1-legacy", "t1", "", report_meta("A800", 1), legacy, True, [])  # no copy at rest
    world.svc.rotate_transport_key(grace_s=0)
    for i in range(3):
        box.enqueue(f"k{i + 2}-good", f"t{i + 2}", "", report_meta(f"A81{i}", 10 + i), {"name": f"Good {i}"}, False, [])
    sender = Sender("http://127.0.0.1:8765", world.tokens["dispA"], outbox=box)
    counts = box.flush(sender, attempts=1, base_s=0, cap_s=0, deadline=1e18)
    states = {i.key: i.state for i in box.items()}
    assert states == {"k1-legacy": "pending", "k2-good": "sent", "k3-good": "sent", "k4-good": "sent"}
    assert counts == {"pending": 1, "sent": 3, "rejected": 0}
    assert "cannot be sealed again" in box.get("k1-legacy").last_error  # type: ignore[union-attr]


def test_a_hold_every_row_meets_still_stops_the_pass(world, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    client = TestClient(create_app(service=world.svc))
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: client)
    box = Outbox(tmp_path / "o.sqlite")
    for i in range(3):
        box.enqueue(f"k{i}", f"t{i}", "", report_meta(f"A82{i}", 20 + i), {"name": f"Row {i}"}, False, [])
    tries: list[str] = []
    sender = Sender("http://127.0.0.1:8765", "kg_not-a-key", outbox=box)
    inner = sender.__call__

    def counting(item):  # type: ignore[no-untyped-def]
        tries.append(item.key)
        return inner(item)

    box.flush(counting, attempts=1, base_s=0, cap_s=0, deadline=1e18)
    assert len(tries) == 1  # a refused API key: the next row would meet the same
    assert box.counts()["pending"] == 3


def test_the_version_says_a_replaced_key_no_longer_rejects() -> None:
    from kinegait.stages.dispatch.telerehab import Telerehab

    # 1.2 rejected a box for a replaced transport key; 1.3 seals it again (sent) or holds it (pending)
    major, minor = (int(x) for x in Telerehab.version.split("."))
    assert (major, minor) >= (1, 3)


def test_a_sender_without_an_outbox_says_so(world, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    from kinegait.stages.common.outbox import Item

    client = TestClient(create_app(service=world.svc))
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: client)
    box = crypto.seal_for(world.svc.transport_public, {"name": "Lone Lou"}, code="A830")
    world.svc.rotate_transport_key(grace_s=0)
    item = Item(key="k-lone", trial="t1", server_url="", state="pending", attempts=0, next_attempt_at=0, last_error="",
                metadata=report_meta("A830", 30), personal=box, personal_sealed=True, response=None)
    res = Sender("http://127.0.0.1:8765", world.tokens["dispA"])(item)
    # it said the row was queued by a dispatcher before the copy at rest, which it need not be
    assert res.hold and not res.row_hold and "this sender has no outbox" in res.error
    assert "queued by a dispatcher before" not in res.error
