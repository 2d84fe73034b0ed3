"""An upload's personal fields update the patient record field by field: fields the upload does
not give (a manifest without that column) keep their values, such as a clinician's notes."""

from __future__ import annotations

from kinegait.server.demo import synthetic_report


def test_upload_without_some_fields_keeps_the_others(world) -> None:  # type: ignore[no-untyped-def]
    pid = world.patients["A001"]
    notes = "left foot drop; ankle-foot orthosis fitted 2026-02"
    r = world.client.patch(f"/api/v1/patients/{pid}", json={"notes": notes, "mrn": "MRN-777"}, headers=world.h("docA"))
    assert r.status_code == 200, r.text
    # The next visit's manifest has a name column only.
    r = world.upload("dispA", "A001", synthetic_report("A001-v2", "A001", seed=41), personal={"name": "Alice Ardent"})
    assert r.status_code == 201, r.text
    got = world.client.get(f"/api/v1/patients/{pid}", headers=world.h("docA")).json()
    assert (got["name"], got["date_of_birth"], got["mrn"], got["notes"]) == ("Alice Ardent", "1950-01-01", "MRN-777",
                                                                             notes)
    # A field the upload gives replaces the stored one; the audit log names it.
    r = world.upload("dispA", "A001", synthetic_report("A001-v3", "A001", seed=42),
                     personal={"name": "Alice Ardent-Smith"})
    assert r.status_code == 201, r.text
    got = world.client.get(f"/api/v1/patients/{pid}", headers=world.h("docA")).json()
    assert got["name"] == "Alice Ardent-Smith" and got["notes"] == notes and got["mrn"] == "MRN-777"
    audit = world.client.get(f"/api/v1/admin/audit?patient_id={pid}", headers=world.h("admin")).json()
    updates = [a["detail"] for a in audit if a["action"] == "patient.update" and a["role"] == "dispatcher"]
    assert updates == ["personal fields: name"]
