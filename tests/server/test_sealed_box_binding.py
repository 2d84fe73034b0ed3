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
