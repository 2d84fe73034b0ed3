"""The server's refusal of a box sealed for a replaced / unknown transport key carries a machine-readable
code, and the dispatcher acts on that code, not on the words of the message (review 3, item 3)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from kg_server_helpers import report_meta  # type: ignore[import-not-found]
from kinegait.server import crypto
from kinegait.server.app import create_app
from kinegait.server.service import ERROR_CODE_HEADER, TRANSPORT_KEY_REPLACED
from kinegait.stages.common.outbox import Outbox
from kinegait.stages.dispatch import telerehab
from kinegait.stages.dispatch.telerehab import Sender


def test_the_refusal_carries_the_code_the_dispatcher_matches(world, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import json

    assert telerehab.TRANSPORT_KEY_REFUSED == TRANSPORT_KEY_REPLACED  # the two sides agree
    assert telerehab.ERROR_CODE_HEADER == ERROR_CODE_HEADER
    old = world.svc.transport_public
    world.svc.rotate_transport_key(grace_s=0)
    box = crypto.seal_for(old, {"name": "Coded Cora"}, code="A850")
    meta = {**report_meta("A850", 3), "patient": {"code": "A850", "sealed": box}}
    r = world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)},
                          headers={**world.h("dispA"), "Idempotency-Key": "kg-code-1"})
    assert r.status_code == 400
    assert r.json()["code"] == TRANSPORT_KEY_REPLACED and r.headers[ERROR_CODE_HEADER] == TRANSPORT_KEY_REPLACED
    assert "made for transport key" in r.json()["detail"]
    # another 400 carries no code
    bad = world.client.post("/api/v1/visits", data={"metadata": json.dumps({**meta, "patient": {"code": "A850",
                                                                                                  "sealed": {}}})},
                            headers={**world.h("dispA"), "Idempotency-Key": "kg-code-2"})
    assert bad.status_code == 400 and "code" not in bad.json() and ERROR_CODE_HEADER not in bad.headers

    # the dispatcher seals again on the code even when the server rewords the message
    from kinegait.server import service as service_mod

    class Reworded(service_mod.UnknownTransportKey):
        def __str__(self) -> str:
            return "the key of this box is gone"

    real = world.svc._transport_priv

    def reworded(kid):  # type: ignore[no-untyped-def]
        try:
            return real(kid)
        except service_mod.UnknownTransportKey as exc:
            raise Reworded(str(exc)) from None

    monkeypatch.setattr(world.svc, "_transport_priv", reworded)
    client = TestClient(create_app(service=world.svc))
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: client)
    ob = Outbox(tmp_path / "o.sqlite")
    ob.enqueue("k-coded", "t1", "", report_meta("A851", 4), crypto.seal_for(old, {"name": "Coded Cora"}, code="A851"),
               True, [], clear_fields={"name": "Coded Cora"})
    got = ob.deliver("k-coded", Sender("http://127.0.0.1:8765", world.tokens["dispA"], outbox=ob), attempts=1,
                     base_s=0, cap_s=0, deadline=1e18)
    assert got.state == "sent", got.last_error
