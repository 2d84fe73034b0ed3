"""A sealed box of personal fields is bound to the patient code of its upload.

The box's associated data was a constant: a box taken from one upload and put into another (a
TLS-terminating proxy, a replayed request) gave that upload's patient another patient's name,
date of birth and MRN. Boxes of dispatchers before the binding (no ``bind``) are accepted as before.
"""

from __future__ import annotations

import json

from kinegait.server import crypto
from kinegait.server.demo import synthetic_report


def _post(world, code: str, box: dict, seed: int):  # type: ignore[no-untyped-def]
    meta = {"patient": {"code": code, "sealed": box}, "report": synthetic_report(f"{code}-b{seed}", code, seed=seed)}
    return world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispA"))


def test_a_box_bound_to_another_patient_is_refused(world) -> None:  # type: ignore[no-untyped-def]
    pub = world.svc.transport_public
    box = crypto.seal_for(pub, {"name": "Alice Ardent", "mrn": "MRN-A001"}, code="A001")
    assert box["bind"] == {"patient.code": "A001"}
    r = _post(world, "A002", box, 1)  # moved into an upload of another patient
    assert r.status_code == 400, r.text
    assert "sealed for patient code 'A001', not for 'A002'" in r.json()["detail"]
    forged = {**box, "bind": {"patient.code": "A002"}}  # its binding rewritten to pass the check
    r = _post(world, "A002", forged, 2)
    assert r.status_code == 400 and "authentication failed" in r.json()["detail"]
    stripped = {k: v for k, v in box.items() if k != "bind"}  # or taken away
    r = _post(world, "A002", stripped, 3)
    assert r.status_code == 400 and "authentication failed" in r.json()["detail"]
    name = world.client.get(f"/api/v1/patients/{world.patients['A002']}", headers=world.h("docA")).json()["name"]
    assert name == "Arthur Amberly"  # unchanged
    r = _post(world, "A001", box, 4)  # its own patient
    assert r.status_code == 201, r.text
    legacy = crypto.seal_for(pub, {"name": "Lee Legacy"})  # a dispatcher before the binding
    assert "bind" not in legacy
    assert _post(world, "A777", legacy, 5).status_code == 201
    assert crypto.open_sealed(world.svc._transport_priv(None), box, code="A001")["mrn"] == "MRN-A001"


def test_a_box_bound_to_another_clinic_is_refused(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Codes are per clinic: a box of clinic A's A001 in clinic B's upload for its own A001 (the
    review's demo, accepted before) is refused; the dispatcher binds its boxes to the clinic that
    an authenticated /api/v1/transport-key names."""
    import httpx
    from kinegait.stages.common.outbox import Outbox
    from kinegait.stages.dispatch.telerehab import Sender

    anon = world.client.get("/api/v1/transport-key").json()
    assert anon["clinic_id"] is None  # public: no clinic without a key
    ka = world.client.get("/api/v1/transport-key", headers=world.h("dispA")).json()
    kb = world.client.get("/api/v1/transport-key", headers=world.h("dispB")).json()
    assert ka["public_key"] == kb["public_key"] == anon["public_key"] and ka["clinic_id"] != kb["clinic_id"]
    assert world.client.get("/api/v1/transport-key", headers={"Authorization": "Bearer kgk_x_y"}).status_code == 401

    pub = world.svc.transport_public
    box = crypto.seal_for(pub, {"name": "Alice Ardent", "mrn": "MRN-A001"}, code="A001", clinic=ka["clinic_id"])
    assert box["bind"] == {"patient.code": "A001", "clinic": ka["clinic_id"]}
    meta = {"patient": {"code": "A001", "sealed": box}, "report": synthetic_report("A001-c1", "A001", seed=21)}
    r = world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispB"))
    assert r.status_code == 400, r.text
    assert f"of clinic {ka['clinic_id']}, not of clinic {kb['clinic_id']}" in r.json()["detail"]
    forged = {**box, "bind": {"patient.code": "A001", "clinic": kb["clinic_id"]}}  # its clinic rewritten
    meta["patient"]["sealed"] = forged
    r = world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispB"))
    assert r.status_code == 400 and "authentication failed" in r.json()["detail"]
    bad = {**box, "bind": {"patient.code": "A001", "clinic": str(kb["clinic_id"])}}
    meta["patient"]["sealed"] = bad
    r = world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispB"))
    assert r.status_code == 400 and "'clinic': CLINIC_ID" in r.json()["detail"]
    meta["patient"]["sealed"] = box  # its own clinic
    r = world.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, headers=world.h("dispA"))
    assert r.status_code in (200, 201), r.text

    # the dispatcher's Sender learns its clinic and binds the boxes it seals to it
    sent: list[dict] = []

    class Spy:
        def get(self, *a, **k):  # type: ignore[no-untyped-def]
            return world.client.get(*a, **k)

        def post(self, *a, **k):  # type: ignore[no-untyped-def]
            sent.append(json.loads(k["data"]["metadata"]))
            return world.client.post(*a, **k)

    monkeypatch.setattr(httpx, "Client", lambda *_a, **_k: Spy())
    outbox = Outbox(world.tmp / "o.sqlite")
    outbox.enqueue("k-b1", "t1", "", {"patient": {"code": "B555"}, "report": synthetic_report("B555", "B555", seed=22)},
                   {"name": "Bea Bound"}, False, [])
    sender = Sender("http://127.0.0.1:8765", world.tokens["dispB"], outbox=outbox)
    got = outbox.deliver("k-b1", sender, attempts=1, base_s=0, cap_s=0, deadline=1e18)
    assert got.state == "sent", got.last_error
    assert sender.clinic_id == kb["clinic_id"]
    assert sent[-1]["patient"]["sealed"]["bind"] == {"patient.code": "B555", "clinic": kb["clinic_id"]}
