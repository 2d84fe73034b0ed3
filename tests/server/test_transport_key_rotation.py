"""Transport key rotation: the server publishes a new key, uploads sealed for the previous one are
accepted during a grace period, and the dispatcher seals for the new one at its next delivery."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from kg_server_helpers import commands_app  # type: ignore[import-not-found]
from kinegait.server import crypto
from kinegait.server.app import create_app
from kinegait.server.demo import synthetic_report
from kinegait.server.service import Service
from kinegait.stages.common.outbox import Outbox
from kinegait.stages.dispatch.telerehab import Sender


def _sealed_upload(world, code: str, pub: str, name: str):  # type: ignore[no-untyped-def]
    import json

    meta = {"patient": {"code": code, "sealed": crypto.seal_for(pub, {"name": name})},
            "report": synthetic_report(f"{code}-v1", code, seed=sum(map(ord, code)))}
    return world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispA"))


def _name(world, pid: int) -> str:  # type: ignore[no-untyped-def]
    return world.client.get(f"/api/v1/patients/{pid}", headers=world.h("docA")).json()["name"]


def test_previous_key_accepted_during_the_grace_then_refused(world) -> None:  # type: ignore[no-untyped-def]
    old = world.client.get("/api/v1/transport-key").json()
    admin = Service(world.svc.settings)  # `kinegait server rotate-transport-key`: another process
    out = admin.rotate_transport_key(grace_s=3600)
    assert out["previous"] == old["kid"] != out["kid"]
    new = world.client.get("/api/v1/transport-key").json()  # the running server publishes it at once
    assert new["kid"] == out["kid"] and new["public_key"] != old["public_key"]
    r = _sealed_upload(world, "A700", old["public_key"], "Olga Old")  # queued before the rotation
    assert r.status_code == 201, r.text
    assert _name(world, r.json()["patient_id"]) == "Olga Old"
    r = _sealed_upload(world, "A701", new["public_key"], "Nora New")
    assert r.status_code == 201 and _name(world, r.json()["patient_id"]) == "Nora New"

    # a second rotation with no grace: the first key is still in its grace, the second's is over
    out2 = admin.rotate_transport_key(grace_s=0)
    assert out2["previous"] == new["kid"]
    r = _sealed_upload(world, "A702", new["public_key"], "Late Lena")
    assert r.status_code == 400 and f"made for transport key {new['kid']}" in r.json()["detail"]
    assert "accepted until" in r.json()["detail"] and "Late Lena" not in r.text
    assert _sealed_upload(world, "A703", old["public_key"], "Olga Again").status_code == 201
    # a key the server never had
    _priv, stranger = crypto.transport_keypair()
    r = _sealed_upload(world, "A704", crypto.b64e(stranger), "Stan Stranger")
    assert r.status_code == 400 and "which this server does not have" in r.json()["detail"]
    # the key whose grace is over was deleted by that lookup (the next rotation has nothing to drop);
    # a restarted server keeps accepting the one in grace
    assert admin.rotate_transport_key(grace_s=60)["dropped"] == []
    restarted = Service(world.svc.settings)
    world.client = TestClient(create_app(service=restarted))
    assert _sealed_upload(world, "A705", old["public_key"], "Olga Third").status_code == 201


def test_a_master_key_rotation_keeps_the_previous_transport_keys(world) -> None:  # type: ignore[no-untyped-def]
    old = world.svc.transport_public
    world.svc.rotate_transport_key(grace_s=3600)
    world.svc.rotate_master_key()
    assert world.svc.retire_old_keys(grace_s=0) == [1]
    fresh = Service(world.svc.settings)
    world.client = TestClient(create_app(service=fresh))
    assert _sealed_upload(world, "A710", old, "Rita Rotated").status_code == 201


def test_the_dispatcher_seals_for_the_new_key(world, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    client = TestClient(create_app(service=world.svc))
    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: client)
    box = Outbox(tmp_path / "o.sqlite")
    old_pub = world.svc.transport_public
    # one row sealed for the server before the rotation, one sealed at rest (the server was down)
    box.enqueue("k-old", "t1", "", {"patient": {"code": "A720"}, "report": synthetic_report("A720", "A720", seed=1)},
                crypto.seal_for(old_pub, {"name": "Queued Quentin"}), True, [])
    box.enqueue("k-rest", "t2", "", {"patient": {"code": "A721"}, "report": synthetic_report("A721", "A721", seed=2)},
                {"name": "Resting Rosa"}, False, [])
    new_kid = world.svc.rotate_transport_key(grace_s=3600)["kid"]
    seen: list[str] = []
    sender = Sender("http://127.0.0.1:8765", world.tokens["dispA"], outbox=box)
    real_seal = crypto.seal_for

    def spy(pub: str, fields, **kw):  # type: ignore[no-untyped-def]
        seen.append(crypto.key_id(crypto.b64d(pub)))
        return real_seal(pub, fields, **kw)

    monkeypatch.setattr(crypto, "seal_for", spy)
    for key in ("k-old", "k-rest"):
        got = box.deliver(key, sender, attempts=1, base_s=0, cap_s=0, deadline=1e18)
        assert got.state == "sent", got.last_error
    assert seen == [new_kid]  # the row sealed at rest was sealed for the new key
    names = {_name(world, box.get(k).response["patient_id"]) for k in ("k-old", "k-rest")}  # type: ignore[union-attr]
    assert names == {"Queued Quentin", "Resting Rosa"}


def test_rotate_transport_key_command(world) -> None:  # type: ignore[no-untyped-def]
    from kinegait.stages.commands.serve import register
    from typer.testing import CliRunner

    app = commands_app(register)

    old = world.client.get("/api/v1/transport-key").json()["kid"]
    common = ["--db", world.svc.settings.db_url, "--key-file", str(world.svc.settings.key_file)]
    r = CliRunner().invoke(app, ["server", "rotate-transport-key", "--grace-days", "2", *common])
    assert r.exit_code == 0, r.output
    new = world.client.get("/api/v1/transport-key").json()["kid"]
    assert new != old and f"transport key {new} active; {old} accepted for 2 more days" in r.output


def test_the_published_key_is_derived_from_the_private_key(world, caplog: pytest.LogCaptureFixture) -> None:  # type: ignore[no-untyped-def]
    """A database writer who puts their own key in server_secrets.public is not published: the key
    is derived from the private key (the review's demo got its key served)."""
    from kinegait.server.models import ServerSecret
    from sqlalchemy import update

    real = world.client.get("/api/v1/transport-key").json()
    _priv, pub = crypto.transport_keypair()
    with world.svc.sessions() as s:
        s.execute(update(ServerSecret).where(ServerSecret.name == "transport-x25519").values(public=crypto.b64e(pub)))
        s.commit()
    with caplog.at_level("ERROR", logger="kinegait.server"):
        got = world.client.get("/api/v1/transport-key").json()
    assert got["public_key"] == real["public_key"] != crypto.b64e(pub) and got["kid"] == real["kid"]
    assert crypto.key_id(pub) in caplog.text and real["kid"] in caplog.text  # said, naming both keys
    assert _sealed_upload(world, "A730", got["public_key"], "Paula Published").status_code == 201
    assert Service(world.svc.settings).transport_public == real["public_key"]  # at start too


@pytest.mark.parametrize("grace", [float("nan"), float("inf"), -1.0])
def test_a_grace_that_is_not_a_finite_time_is_refused(world, grace: float) -> None:  # type: ignore[no-untyped-def]
    from kinegait.server.service import ServiceError

    kid = world.client.get("/api/v1/transport-key").json()["kid"]
    with pytest.raises(ServiceError, match="finite number of seconds >= 0"):
        world.svc.rotate_transport_key(grace)
    assert world.client.get("/api/v1/transport-key").json()["kid"] == kid  # not rotated


def test_the_command_refuses_a_nan_grace(world) -> None:  # type: ignore[no-untyped-def]
    from kinegait.stages.commands.serve import register
    from typer.testing import CliRunner

    app = commands_app(register)

    kid = world.client.get("/api/v1/transport-key").json()["kid"]
    common = ["--db", world.svc.settings.db_url, "--key-file", str(world.svc.settings.key_file)]
    for value in ("nan", "inf", "1e400"):
        r = CliRunner().invoke(app, ["server", "rotate-transport-key", "--grace-days", value, *common])
        text = " ".join(r.output.replace("│", " ").split())
        assert r.exit_code == 2 and "--grace-days" in text, r.output
        if value != "nan":  # nan: refused by this typer's own check already, with its message
            assert "must be a finite number of days >= 0" in text, r.output
    assert world.client.get("/api/v1/transport-key").json()["kid"] == kid


def _previous_keys(world) -> list[str]:  # type: ignore[no-untyped-def]
    from kinegait.server.models import ServerSecret
    from sqlalchemy import select

    with world.svc.sessions() as s:
        return sorted(s.scalars(select(ServerSecret.name).where(ServerSecret.name.startswith("transport-x25519:"))))


def test_an_expired_replaced_key_is_deleted_on_lookup_and_at_start(world) -> None:  # type: ignore[no-untyped-def]
    old = world.client.get("/api/v1/transport-key").json()
    world.svc.rotate_transport_key(grace_s=0)
    assert _previous_keys(world) == [f"transport-x25519:{old['kid']}"]
    r = _sealed_upload(world, "A740", old["public_key"], "Ernst Expired")
    assert r.status_code == 400 and "accepted until" in r.json()["detail"]
    assert _previous_keys(world) == []  # deleted at once, not at the next rotation
    r = _sealed_upload(world, "A740", old["public_key"], "Ernst Expired")
    assert r.status_code == 400 and "does not have" in r.json()["detail"]
    mid = world.client.get("/api/v1/transport-key").json()
    world.svc.rotate_transport_key(grace_s=0)
    assert _previous_keys(world) == [f"transport-x25519:{mid['kid']}"]
    Service(world.svc.settings)  # a start deletes it too
    assert _previous_keys(world) == []
