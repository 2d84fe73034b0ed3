"""No personal field reaches the server in clear: report-folder + telerehab in a real pipeline run.

QA found report.html uploaded as report-folder wrote it ("Subject P042 · name: Jane Doe,
date_of_birth: 1950-02-03, mrn: MRN123 ..."), stored unencrypted. The run below uses
pipelines/mocap.yaml (the same report-folder node as paper.yaml) extended with the README's
telerehab node, on a manifest with name, date_of_birth and mrn columns, against a real server
process. Every stored artifact, every stored visit and the database file itself must be free
of the personal values, and a clinician of the clinic still reads them from the sealed record.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml
from kg_server_helpers import PASSWORD, clinic_server  # type: ignore[import-not-found]
from kinegait.server.models import ArtifactFile, Patient, Visit
from kinegait.server.service import Service, Settings
from kinegait.stages.common.exporters import to_opensim_frame, trc_text
from kinegait.stages.common.walker import walker_markers
from kinegait.stages.dispatch.report_folder import manifest_html
from kinegait.stages.dispatch.telerehab import API_KEY_ENV, URL_ENV, deidentify_artifact, personal_fields_in

from kinegait.cohort import resolve_trials
from kinegait.runner import RunOptions, run_pipeline
from kinegait.spec import pipeline_from_dict

REPO = Path(__file__).resolve().parents[2]
PATIENTS = {"P042": {"name": "Jane Doe", "date_of_birth": "1950-02-03", "mrn": "MRN123"},
            "P043": {"name": "Zoë O'Brien-Smith", "date_of_birth": "1961-11-30", "mrn": "MRN-99817"}}


def _spec() -> dict:
    spec = yaml.safe_load((REPO / "pipelines" / "mocap.yaml").read_text())
    spec["stages"]["telerehab"] = {"use": "telerehab", "inputs": {"gait": "analyze.gait", "files": "report.receipt"},
                                   "with": {"attempts": 2, "backoff_base_s": 0.2, "max_wait_s": 10.0}}
    return spec


def _cohort(d: Path) -> Path:
    d.mkdir(parents=True)
    rows = []
    for i, (code, person) in enumerate(PATIENTS.items()):
        m, _ = walker_markers(4.0, rate_hz=30.0, seed=i, noise_m=0.001)
        keep = np.setdiff1d(np.arange(m.time_s.size), [20, 21, 70])  # dropped frames
        f = d / f"{code.lower()}_walk.trc"
        pos = to_opensim_frame(m.position_m[keep], m.vertical_axis, m.progression_axis)
        f.write_text(trc_text(list(m.labels), m.time_s[keep], pos, 30.0, f.name))
        rows.append({"trial": str(f), "subject": code, **person, "visit": "week1", "visit_date": "2026-05-0" + str(i + 1)})
    man = d / "cohort.csv"
    with man.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return man


def _forms(value: str) -> list[bytes]:
    """The byte strings a value may take in a file: UTF-8, Latin-1, HTML- and JSON-escaped, any case."""
    import html

    texts = {value, value.upper(), value.lower(), html.escape(value), json.dumps(value)[1:-1]}
    out = {t.encode("utf-8") for t in texts}
    out |= {t.encode("latin-1") for t in texts if all(ord(c) < 256 for c in t)}
    return sorted(out)


@pytest.mark.slow
def test_no_personal_value_in_any_stored_artifact(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    db, key, srv = clinic_server(tmp_path, "Gait Lab North", monkeypatch, API_KEY_ENV)
    srv.start()
    monkeypatch.setenv(URL_ENV, srv.url)
    out = tmp_path / "out"
    try:
        res = run_pipeline(pipeline_from_dict(_spec()), resolve_trials([str(_cohort(tmp_path / "in"))]),
                           RunOptions(out_dir=out))
        assert not res.failures, res.failures
        # The local report keeps the personal data (README: the clinic's machine) ...
        local = (out / "p042_walk" / "report.html").read_text()
        assert "Jane Doe" in local and "MRN123" in local
        # ... an authorised clinician reads them from the sealed record, through the API
        c = httpx.Client(base_url=srv.url, timeout=30)
        tok = c.post("/api/v1/auth/token", json={"username": "alice", "password": PASSWORD}).json()["access_token"]
        h = {"Authorization": f"Bearer {tok}"}
        patients = c.get("/api/v1/patients", headers=h).json()
        assert {p["code"] for p in patients} == set(PATIENTS)
        for p in patients:
            detail = c.get(f"/api/v1/patients/{p['id']}", headers=h).json()
            for field, value in PATIENTS[p["code"]].items():
                assert detail[field] == value, (field, detail)
        # every artifact was uploaded (none withheld) and is served with a sensible type
        visits = c.get(f"/api/v1/patients/{patients[0]['id']}/visits", headers=h).json()
        v = c.get(f"/api/v1/visits/{visits[0]['id']}", headers=h).json()
        types = {a["name"]: a["media_type"] for a in v["artifacts"]}
        assert set(types) == {"report.html", "spatiotemporal.csv", "trajectories.c3d", "trajectories.trc"}, types
        for name, want in (("trajectories.c3d", "application/octet-stream"), ("report.html", "text/html"),
                           ("spatiotemporal.csv", "text/csv"), ("trajectories.trc", "text/plain")):
            assert types[name].split(";")[0] == want
            r = c.get(f"/api/v1/visits/{visits[0]['id']}/artifacts/{name}", headers=h)
            assert r.status_code == 200 and r.headers["content-type"].split(";")[0] == want
        page = c.get(f"/api/v1/visits/{visits[0]['id']}/artifacts/report.html", headers=h).text
        code = patients[0]["code"]
        assert f"Subject {code}" in page and "visit: week1" in page  # the rest of the manifest stays
        c.close()
    finally:
        srv.stop()
    svc = Service(Settings(db_url=db, key_file=key, create_key=False))
    stored: list[tuple[str, bytes]] = []
    with svc.sessions() as s:
        for a in s.query(ArtifactFile):
            stored.append((f"artifact {a.name}", bytes(a.data)))
        for v in s.query(Visit):
            stored.append((f"visit {v.id}", json.dumps([v.report, v.cycle_knee, v.spec, v.provenance]).encode()))
        n_patients = s.query(Patient).count()
    svc.engine.dispose()
    assert n_patients == 2 and sum(n.startswith("artifact") for n, _ in stored) == 8
    stored.append(("database file", (tmp_path / "srv.db").read_bytes()))
    for person in PATIENTS.values():
        for field, value in person.items():
            for form in _forms(value):
                for what, data in stored:
                    assert form not in data, f"{field} {form!r} stored in clear in the {what}"


def test_deidentify_replaces_the_manifest_element_and_the_search_catches_the_rest() -> None:
    personal = {"name": "Jane Doe", "date_of_birth": "1950-02-03", "mrn": "MRN123"}
    columns = {f: f for f in personal}
    full = {**personal, "visit": "week1"}
    page = (f'<p class="meta">Subject P042{manifest_html(full)} · events</p>'
            '<img src="data:image/png;base64,SmFuZSBEb2U=">').encode()
    assert set(personal_fields_in("report.html", page, personal)) == set(personal)
    clean = deidentify_artifact("report.html", page, {"visit": "week1"}, columns)
    assert personal_fields_in("report.html", clean, personal) == [] and b"visit: week1" in clean
    # a page without the element (another writer's): nothing to replace, the search finds it
    other = b"<h1>Report of JANE   DOE</h1><p>born 1950-02-03</p>"
    assert deidentify_artifact("report.html", other, {}, columns) == other
    assert personal_fields_in("report.html", other, personal) == ["name", "date_of_birth"]
    # a JSON report's manifest is cleaned; escaped forms are found
    doc = json.dumps({"trial": "t", "manifest": {**full, "name": "Zoë O'Brien"}}).encode()
    got = json.loads(deidentify_artifact("gait.json", doc, {}, columns))
    assert got["manifest"] == {"visit": "week1"}
    assert personal_fields_in("x.json", doc, {"name": "Zoë O'Brien"}) == ["name"]
    assert personal_fields_in("x.html", b"<b>Zo&euml;</b> O&#x27;Brien", {"name": "O'Brien"}) == ["name"]
    # not inside a longer number or word: an MRN 4711 is not a coordinate 14711.2
    assert personal_fields_in("t.trc", b"1\t0.4711\t14711.2\t47110\t4711.5", {"mrn": "4711"}) == []
    assert personal_fields_in("r.html", b"<p>MRN 4711.</p>", {"mrn": "4711"}) == ["mrn"]
    assert personal_fields_in("t.csv", b"mrn,4711\n", {"mrn": "4711"}) == ["mrn"]


def test_withheld_artifact_is_listed_not_uploaded(tmp_path: Path) -> None:
    from kinegait.stages.dispatch.telerehab import Telerehab

    from kinegait.artifacts import DispatchReceipt

    d = tmp_path / "t"
    d.mkdir()
    (d / "notes.txt").write_text("Patient Jane Doe walked well")
    (d / "spatiotemporal.csv").write_text("kind,side\nstep,L\n")
    rc = DispatchReceipt(destination=str(d), items=[{"kind": "txt", "path": str(d / "notes.txt")},
                                                    {"kind": "csv", "path": str(d / "spatiotemporal.csv")}])
    files, skipped = Telerehab()._collect_files(rc, {"name": "Jane Doe"}, {})
    assert [f[0] for f in files] == ["spatiotemporal.csv"] and files[0][1].startswith("text/csv")
    assert skipped == [("notes.txt", "contains personal data (name)")]
