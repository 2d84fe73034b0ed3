"""A telerehab upload whose artifacts were not there yet is made again once they exist.

QA: a run in which every file of the ``files`` receipt was skipped as not found (report-folder's
files not written yet, or deleted) uploaded 0 files; the node's product was then up to date and
the next ``kinegait run`` never delivered them. ``Telerehab.undelivered`` now gives a reason to
deliver again for files skipped as missing, not for files withheld on purpose.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import ClassVar

import pytest
from kg_server_helpers import clinic_server  # type: ignore[import-not-found]
from kinegait.server.models import ArtifactFile, Visit
from kinegait.server.service import Service, Settings
from kinegait.stages.dispatch.telerehab import API_KEY_ENV, URL_ENV, Telerehab

from kinegait.artifacts import DispatchReceipt, GaitResult
from kinegait.cohort import resolve_trials
from kinegait.registry import registry
from kinegait.runner import RunOptions, plan_pipeline, run_pipeline
from kinegait.spec import pipeline_from_dict
from kinegait.stage import DispatchStage, Port, StageContext
from kinegait.store import TrialStore

FILES = {"report.html": b"<html><p>week1 report</p></html>", "spatiotemporal.csv": b"kind,side\nstep,L\n",
         "notes.txt": b"Walked with Mary Seacole's cane"}  # the last one holds the patient's name


class LateFiles(DispatchStage):
    """Lists artifacts another process writes into ``<out>/<trial>/`` (they may not be there yet)."""

    name = "kg-late-files"
    version = "1"
    inputs: ClassVar = {"gait": Port(GaitResult)}

    def run(self, ctx: StageContext, **inputs):  # type: ignore[no-untyped-def]
        assert ctx.out_dir is not None
        folder = ctx.out_dir / ctx.trial.trial_id
        return {"receipt": DispatchReceipt(destination=str(folder),
                                           items=[{"kind": "file", "path": str(folder / n)} for n in FILES])}


SPEC = {"kinegait": 1, "name": "late", "stages": {
    "src": {"use": "kg-synth"},
    "det": {"use": "kg-bright"},
    "ident": {"use": "kg-collect"},
    "an": {"use": "kg-summary"},
    "files": {"use": "kg-late-files", "inputs": {"gait": "an.gait"}},
    "tele": {"use": "telerehab", "inputs": {"gait": "an.gait", "files": "files.receipt"},
             "with": {"attempts": 2, "backoff_base_s": 0.2, "max_wait_s": 10.0}},
}}


def _cohort(d: Path) -> Path:
    d.mkdir(parents=True)
    f = d / "t0.synth.yaml"
    f.write_text("n_frames: 12\nseed: 0\n")
    man = d / "cohort.csv"
    with man.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["trial", "subject", "name", "visit", "visit_date"])
        w.writeheader()
        w.writerow({"trial": str(f), "subject": "S1", "name": "Mary Seacole", "visit": "week1",
                    "visit_date": "2026-04-01"})
    return man


def _stored(db: str, key: Path) -> tuple[int, dict[str, bytes]]:
    """(number of visits, artifact name -> bytes) on the server."""
    svc = Service(Settings(db_url=db, key_file=key, create_key=False))
    try:
        with svc.sessions() as s:
            return s.query(Visit).count(), {a.name: bytes(a.data) for a in s.query(ArtifactFile)}
    finally:
        svc.engine.dispose()


@pytest.mark.slow
def test_files_missing_at_the_first_upload_are_uploaded_by_the_next_run(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    db, key, srv = clinic_server(tmp_path, "Clinic A", monkeypatch, API_KEY_ENV)
    registry.register(LateFiles)
    try:
        srv.start()
        monkeypatch.setenv(URL_ENV, srv.url)
        pipe, trials, out = pipeline_from_dict(SPEC), resolve_trials([str(_cohort(tmp_path / "in"))]), tmp_path / "out"
        opts = RunOptions(out_dir=out)

        def run() -> dict[str, dict]:
            res = run_pipeline(pipe, trials, opts)
            assert not res.failures, res.failures
            return {r["node"]: r for r in res.results}

        def receipt() -> DispatchReceipt:
            return TrialStore.open(out / "t0.zarr").read_product("tele", "receipt", DispatchReceipt)

        # 1. the files are not there: the visit is uploaded without them, the receipt says why
        assert run()["tele"]["status"] == "ran"
        rc = receipt()
        (upload,) = [i for i in rc.items if i["kind"] == "upload"]
        assert upload["state"] == "sent" and upload["files"] == []
        skipped = {i["name"]: i["reason"] for i in rc.items if i["kind"] == "skipped-file"}
        assert set(skipped) == set(FILES) and all(r.startswith("not found: ") for r in skipped.values()), skipped
        assert _stored(db, key) == (1, {})
        # 2. the files appear (the lister's product stays cached): the plan redoes the upload
        (out / "t0").mkdir(exist_ok=True)
        for n, data in FILES.items():
            (out / "t0" / n).write_bytes(data)
        plan = {r["node"]: r for r in plan_pipeline(pipe, trials, opts)}
        assert plan["files"]["status"] == "cached", plan["files"]
        assert plan["tele"]["status"] == "run", plan["tele"]
        assert plan["tele"]["reason"].startswith("delivery to redo: 3 file(s)") and "report.html" in plan["tele"]["reason"]
        rows = run()
        assert rows["files"]["status"] == "cached" and rows["tele"]["status"] == "ran", rows["tele"]
        rc = receipt()
        (upload,) = [i for i in rc.items if i["kind"] == "upload"]
        assert upload["state"] == "sent" and sorted(upload["files"]) == ["report.html", "spatiotemporal.csv"]
        # the file holding the patient's name stays withheld, on purpose
        assert [(i["name"], i["reason"]) for i in rc.items if i["kind"] == "skipped-file"] == [
            ("notes.txt", "contains personal data (name)")]
        n_visits, arts = _stored(db, key)
        assert n_visits == 1  # the same report: its visit gets the files, no second visit
        assert arts == {n: FILES[n] for n in ("report.html", "spatiotemporal.csv")}
        # 3. delivered: a withheld file is no reason to upload again
        assert Telerehab.undelivered(rc, out) is None
        assert run()["tele"]["status"] == "cached"
        assert _stored(db, key) == (1, arts)
    finally:
        registry.unregister(LateFiles.name)
        srv.stop()


def test_only_missing_files_call_for_a_new_upload() -> None:
    def rc(*reasons: str) -> DispatchReceipt:
        items = [{"kind": "upload", "key": "kg-1", "state": "sent", "files": []}]
        return DispatchReceipt(destination="http://x", items=items + [
            {"kind": "skipped-file", "name": f"f{i}.csv", "reason": r} for i, r in enumerate(reasons)])

    assert Telerehab.undelivered(rc(), None) is None
    assert Telerehab.undelivered(rc("contains personal data (name)", "30000000 bytes > max_file_mb",
                                    "another file has the same name"), Path("/tmp")) is None
    why = Telerehab.undelivered(rc("contains personal data (mrn)", "not found: /o/t/f1.csv"), Path("/o"))
    assert why is not None and "1 file(s)" in why and "f1.csv" in why and "f0.csv" not in why
