"""Fixtures of the server tests: a server with two clinics, one user per role and some visits."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

# Helper modules of this folder (kg_server_helpers) are imported by the tests.
if str(Path(__file__).parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).parent))

pytest.importorskip("fastapi")
from fastapi.testclient import TestClient
from kinegait.server.app import create_app
from kinegait.server.crypto import seal_for
from kinegait.server.demo import synthetic_report
from kinegait.server.service import Service, Settings

PASSWORD = "correct horse battery"


@dataclass
class World:
    """A populated server. ``tokens[user]`` are bearer credentials; ``patients``/``visits`` ids by name."""

    svc: Service
    client: TestClient
    tmp: Path
    tokens: dict[str, str] = field(default_factory=dict)
    patients: dict[str, int] = field(default_factory=dict)
    visits: dict[str, int] = field(default_factory=dict)

    def h(self, who: str | None) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[who]}"} if who else {}

    def upload(self, key_user: str, code: str, report: dict[str, Any], personal: dict[str, str] | None = None,
               files: list[tuple[str, bytes]] | None = None, visit: dict[str, str] | None = None,
               sealed: bool = True, **extra: Any):  # type: ignore[no-untyped-def]
        patient: dict[str, Any] = {"code": code}
        if personal is not None:
            if sealed:
                patient["sealed"] = seal_for(self.svc.transport_public, personal)
            else:
                patient["personal"] = personal
        meta = {"patient": patient, "report": report, "visit": visit or {}, **extra}
        mp = [("files", (n, d, "application/octet-stream")) for n, d in files or []]
        return self.client.post("/api/v1/visits", data={"metadata": json.dumps(meta)}, files=mp or None,
                                headers=self.h(key_user))


def make_world(tmp: Path, db_url: str | None = None) -> World:
    settings = Settings(db_url=db_url or f"sqlite:///{tmp / 'server.db'}", key_file=tmp / "master.key",
                        max_upload_bytes=2_000_000, max_artifact_bytes=1_000_000, research_min_group=1,
                        argon2_time_cost=1, argon2_memory_kib=1024)
    svc = Service(settings)
    w = World(svc=svc, client=TestClient(create_app(service=svc)), tmp=tmp)
    svc.create_clinic("Clinic A")
    svc.create_clinic("Clinic B")
    for name, role, clinic in (("admin", "admin", None), ("docA", "clinician", "Clinic A"),
                               ("docB", "clinician", "Clinic B"), ("docB2", "clinician", "Clinic B"),
                               ("research", "researcher", None)):
        svc.create_user(name, PASSWORD, role, clinic=clinic)
    w.tokens["dispA"] = svc.create_api_key("Clinic A")[1]
    w.tokens["dispB"] = svc.create_api_key("Clinic B")[1]
    for i, (who, code, name) in enumerate((("dispA", "A001", "Alice Ardent"), ("dispA", "A002", "Arthur Amberly"),
                                           ("dispB", "B001", "Bertha Bramble"))):
        r = w.upload(who, code, synthetic_report(f"{code}-v1", code, seed=i, manifest={"visit": "week0"}),
                     personal={"name": name, "date_of_birth": "1950-01-0" + str(i + 1), "mrn": f"MRN-{code}",
                               "notes": f"notes about {name}"},
                     files=[("report.html", f"<html>{code}</html>".encode())],
                     visit={"label": "week0", "date": "2026-01-05", "condition": "post-stroke"})
        assert r.status_code == 201, r.text
        w.patients[code] = r.json()["patient_id"]
        w.visits[code] = r.json()["visit_id"]
    svc.create_user("patA1", PASSWORD, "patient", patient_id=w.patients["A001"])
    # docB2 also follows patient A002 of clinic A.
    svc.assign("docB2", w.patients["A002"])
    for name in ("admin", "docA", "docB", "docB2", "research", "patA1"):
        r = w.client.post("/api/v1/auth/token", json={"username": name, "password": PASSWORD})
        assert r.status_code == 200, r.text
        w.tokens[name] = r.json()["access_token"]
    return w


@pytest.fixture
def world(tmp_path: Path) -> World:
    return make_world(tmp_path)


@pytest.fixture(scope="module")
def mworld(tmp_path_factory: pytest.TempPathFactory) -> World:
    """A world shared by a module's read-mostly tests."""
    return make_world(tmp_path_factory.mktemp("world"))
