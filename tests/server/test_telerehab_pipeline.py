"""The telerehab dispatcher inside a real pipeline run (kgtest plugins), fed by a cohort manifest."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from kg_server_helpers import ServerProcess, commands_app  # type: ignore[import-not-found]
from kinegait.server.models import Patient, Visit
from kinegait.server.service import Service, Settings
from kinegait.stages.dispatch.telerehab import API_KEY_ENV, URL_ENV

from kinegait.cohort import resolve_trials
from kinegait.runner import RunOptions, run_pipeline
from kinegait.spec import pipeline_from_dict

SPEC = {"kinegait": 1, "name": "tele", "stages": {
    "src": {"use": "kg-synth"},
    "det": {"use": "kg-bright"},
    "ident": {"use": "kg-collect"},
    "an": {"use": "kg-summary"},
    "tele": {"use": "telerehab", "inputs": {"gait": "an.gait"},
             "with": {"attempts": 2, "backoff_base_s": 0.2, "max_wait_s": 1.0}},
}}
NAMES = ["Mary Seacole", "Florence Nightingale", "Mary Seacole"]


def _cohort(d: Path) -> Path:
    d.mkdir(parents=True)
    rows = []
    for i, name in enumerate(NAMES):
        f = d / f"t{i}.synth.yaml"
        f.write_text(f"n_frames: 12\nseed: {i}\n")
        subject = "S1" if name.startswith("Mary") else "S2"
        rows.append({"trial": str(f), "subject": subject, "name": name, "mrn": f"MRN-{subject}",
                     "visit": f"week{i}", "visit_date": f"2026-04-0{i + 1}"})
    man = d / "cohort.csv"
    with man.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return man


@pytest.mark.slow
def test_pipeline_queues_while_down_then_flush_delivers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from kinegait.stages.commands.dispatch import register
    from typer.testing import CliRunner

    db, key = f"sqlite:///{tmp_path / 'srv.db'}", tmp_path / "srv.key"
    svc = Service(Settings(db_url=db, key_file=key))
    svc.create_clinic("Clinic A")
    monkeypatch.setenv(API_KEY_ENV, svc.create_api_key("Clinic A")[1])
    svc.engine.dispose()
    srv = ServerProcess(db, key)
    monkeypatch.setenv(URL_ENV, srv.url)
    out = tmp_path / "out"
   # The server is down during the run: everything is queued and the run says so.
    res = run_pipeline(pipeline_from_dict(SPEC), resolve_trials([str(_cohort(tmp_path / "in"))]),
                       RunOptions(out_dir=out))
    assert not res.failures, res.failures
    status = json.loads((out / "telerehab-status.json").read_text())
    assert status["counts"]["pending"] == 3 and len(status["queued"]) == 3
    assert (out / "telerehab-status.json").stat().st_mode & 0o077 == 0 # owner-only, as the outbox
    app = commands_app(register)

    srv.start()
    try:
        r = CliRunner().invoke(app, ["dispatch", "flush", str(out)])
        assert r.exit_code == 0 and "sent 3, still queued 0" in r.output, r.output
    finally:
        srv.stop()
    svc = Service(Settings(db_url=db, key_file=key, create_key=False))
    with svc.sessions() as s:
        people = {p.code: svc.personal(p) for p in s.query(Patient)}
        visits = s.query(Visit).order_by(Visit.visit_date).all()
        assert [v.label for v in visits] == ["week0", "week1", "week2"]
        assert all("name" not in v.report["manifest"] and "mrn" not in v.report["manifest"] for v in visits)
       # The pipeline that produced each visit travels with it (spec and per-product provenance).
        assert "kg-summary" in visits[0].spec and "kg-bright" in visits[0].spec
        assert visits[0].provenance["products"]["an"]["plugin"] == "kg-summary"
    assert people == {"S1": {"name": "Mary Seacole", "mrn": "MRN-S1"},
                      "S2": {"name": "Florence Nightingale", "mrn": "MRN-S2"}}
    svc.engine.dispose()
