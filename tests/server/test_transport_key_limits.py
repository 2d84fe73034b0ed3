"""Replaced transport keys (review 3, items 4-6): one that does not open no longer stops the server's
start; a grace is at most 365 days; a public column that names another key is logged once, not on
every read of the published key."""

from __future__ import annotations

import logging

import pytest
from kg_server_helpers import commands_app  # type: ignore[import-not-found]
from kinegait.server.models import AuditLog, ServerSecret
from kinegait.server.service import Service, ServiceError
from sqlalchemy import select, update


def test_a_replaced_key_that_does_not_open_is_skipped_at_start(world, caplog) -> None:  # type: ignore[no-untyped-def]
    world.svc.rotate_transport_key(grace_s=3600)
    with world.svc.sessions() as s:
        prev = s.scalar(select(ServerSecret).where(ServerSecret.name.startswith("transport-x25519:")))
        name = prev.name
        s.execute(update(ServerSecret).where(ServerSecret.name == name).values(
            ciphertext=bytes(prev.ciphertext[:-1]) + bytes([prev.ciphertext[-1] ^ 1])))
        s.commit()
    with caplog.at_level(logging.ERROR, logger="kinegait.server"):
        svc = Service(world.svc.settings)  # raised CryptoError
    assert any(name in r.getMessage() and "does not open" in r.getMessage() for r in caplog.records)
    with svc.sessions() as s:
        assert s.get(ServerSecret, name) is not None  # left as it is
        assert s.scalar(select(AuditLog).where(AuditLog.action == "transport_key.integrity")) is not None
    assert svc.rotate_transport_key(grace_s=60)["kid"]  # a rotation goes on past it too


@pytest.mark.parametrize("grace", [1e300, 365 * 86400.0 + 1])
def test_a_grace_beyond_a_year_is_refused(world, grace: float) -> None:  # type: ignore[no-untyped-def]
    kid = world.client.get("/api/v1/transport-key").json()["kid"]
    with pytest.raises(ServiceError, match=r"at most 3\.1536e\+07 \(365 days\)"):
        world.svc.rotate_transport_key(grace)
    assert world.client.get("/api/v1/transport-key").json()["kid"] == kid
    assert world.svc.rotate_transport_key(365 * 86400.0)["previous"] == kid  # the bound itself is accepted


def test_the_command_refuses_a_grace_beyond_a_year(world) -> None:  # type: ignore[no-untyped-def]
    from kinegait.stages.commands.serve import register
    from typer.testing import CliRunner

    app = commands_app(register)

    kid = world.client.get("/api/v1/transport-key").json()["kid"]
    common = ["--db", world.svc.settings.db_url, "--key-file", str(world.svc.settings.key_file)]
    for value in ("1e300", "366"):
        r = CliRunner().invoke(app, ["server", "rotate-transport-key", "--grace-days", value, *common])
        text = " ".join(r.output.replace("│", " ").split())
        assert r.exit_code == 2 and "--grace-days" in text and "must be at most 365 days" in text, r.output
    assert world.client.get("/api/v1/transport-key").json()["kid"] == kid


def test_the_public_column_mismatch_is_logged_once(world, caplog) -> None:  # type: ignore[no-untyped-def]
    from kinegait.server import crypto

    real = world.client.get("/api/v1/transport-key").json()["public_key"]
    _priv, pub = crypto.transport_keypair()
    with world.svc.sessions() as s:
        s.execute(update(ServerSecret).where(ServerSecret.name == "transport-x25519").values(public=crypto.b64e(pub)))
        s.commit()
    with caplog.at_level(logging.ERROR, logger="kinegait.server"):
        for _ in range(20):
            assert world.client.get("/api/v1/transport-key").json()["public_key"] == real
    assert sum("its public column is key" in r.getMessage() for r in caplog.records) == 1


def test_a_box_for_a_replaced_key_that_does_not_open_is_refused_with_the_code(world) -> None:  # type: ignore[no-untyped-def]
    """The fix helper's leftover: such a box got a plain 400, so the dispatcher rejected the row where it can
    seal it again from its copy at rest; now the refusal carries transport_key_replaced as for a key gone."""
    import json

    from kg_server_helpers import report_meta  # type: ignore[import-not-found]
    from kinegait.server import crypto
    from kinegait.server.service import ERROR_CODE_HEADER, TRANSPORT_KEY_REPLACED

    old = world.svc.transport_public
    world.svc.rotate_transport_key(grace_s=3600)
    with world.svc.sessions() as s:
        prev = s.scalar(select(ServerSecret).where(ServerSecret.name.startswith("transport-x25519:")))
        s.execute(update(ServerSecret).where(ServerSecret.name == prev.name).values(
            ciphertext=bytes(prev.ciphertext[:-1]) + bytes([prev.ciphertext[-1] ^ 1])))
        s.commit()
    svc = Service(world.svc.settings)  # a fresh process: the replaced key not opened yet
    box = crypto.seal_for(old, {"name": "Tampered Tom"}, code="A870")
    meta = {**report_meta("A870", 5), "patient": {"code": "A870", "sealed": box}}
    from fastapi.testclient import TestClient
    from kinegait.server.app import create_app

    client = TestClient(create_app(service=svc))
    r = client.post("/api/v1/visits", data={"metadata": json.dumps(meta)},
                    headers={**world.h("dispA"), "Idempotency-Key": "kg-tampered-1"})
    assert r.status_code == 400, r.text
    assert r.json()["code"] == TRANSPORT_KEY_REPLACED and r.headers[ERROR_CODE_HEADER] == TRANSPORT_KEY_REPLACED
    assert "its stored copy cannot be used" in r.json()["detail"]
