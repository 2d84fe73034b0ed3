"""An idempotency key names one upload of one patient: reused for another patient's upload it is
refused (the files went into the first patient's visit), and other clinics' keys never match."""

from __future__ import annotations

import json

from kinegait.server.demo import synthetic_report
from kinegait.server.models import ArtifactFile, Visit
from sqlalchemy import select


def _post(w, who: str, code: str, seed: int, key: str, files=None):  # type: ignore[no-untyped-def]
    meta = {"patient": {"code": code}, "report": synthetic_report(f"{code}-k{seed}", code, seed=seed)}
    return w.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, files=files,
                         headers={**w.h(who), "Idempotency-Key": key})


def test_key_reused_for_another_patient_is_refused(world) -> None:  # type: ignore[no-untyped-def]
    r = _post(world, "dispA", "A001", 61, "kg-shared")
    assert r.status_code == 201, r.text
    first = r.json()["visit_id"]
    r = _post(world, "dispA", "A002", 62, "kg-shared", files=[("files", ("notes.txt", b"A002's data", "text/plain"))])
    assert r.status_code == 422 and "another patient" in r.json()["detail"], r.text
    with world.svc.sessions() as s:
        assert s.scalars(select(ArtifactFile.name).where(ArtifactFile.visit_id == first)).all() == []
        assert s.get(Visit, first).patient_id == world.patients["A001"]  # type: ignore[union-attr]
    # The same patient's retry with the key is still answered with its visit.
    r = _post(world, "dispA", "A001", 61, "kg-shared")
    assert r.status_code == 200 and r.json()["visit_id"] == first
    # Another clinic's upload with the same key is its own visit.
    r = _post(world, "dispB", "B001", 63, "kg-shared")
    assert r.status_code == 201 and r.json()["patient_id"] == world.patients["B001"]
