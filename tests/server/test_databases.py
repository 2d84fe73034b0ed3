"""The same storage behaviour on SQLite and PostgreSQL (PostgreSQL runs when KINEGAIT_TEST_PG_URL is set).

``.ci/services.sh`` starts a local PostgreSQL server and sets KINEGAIT_TEST_PG_URL; the
PostgreSQL database is wiped by these tests, so point the variable at a throw-away database.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest
from kg_server_helpers import make_world  # type: ignore[import-not-found]
from kinegait.server.db import make_engine
from kinegait.server.demo import synthetic_report
from kinegait.server.models import Visit
from sqlalchemy import inspect, text

PG_URL = os.environ.get("KINEGAIT_TEST_PG_URL", "")


def _wipe_pg(url: str) -> None:
    engine = make_engine(url)
    with engine.begin() as conn:
        for t in inspect(conn).get_table_names():
            conn.execute(text(f'DROP TABLE IF EXISTS "{t}" CASCADE'))
    engine.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_world(request: pytest.FixtureRequest, tmp_path: Path):  # type: ignore[no-untyped-def]
    if request.param == "postgresql":
        if not PG_URL:
            pytest.skip("PostgreSQL tests need KINEGAIT_TEST_PG_URL (set by .ci/services.sh)")
        _wipe_pg(PG_URL)
        w = make_world(tmp_path, db_url=PG_URL)
    else:
        w = make_world(tmp_path)
    yield w
    w.svc.engine.dispose()


def _all_text(w) -> str:  # type: ignore[no-untyped-def]
    """Every row of every table as the database renders it (bytea as hex / blobs as bytes)."""
    out = []
    with w.svc.engine.connect() as conn:
        for t in inspect(conn).get_table_names():
            for row in conn.execute(text(f'SELECT * FROM "{t}"')):
                for v in row:
                    if isinstance(v, memoryview):
                        v = bytes(v)
                    out.append(v.decode("latin-1") if isinstance(v, bytes) else str(v))
    return "\n".join(out)


def test_upload_query_and_encryption_at_rest(db_world) -> None:  # type: ignore[no-untyped-def]
    w = db_world
    rep = synthetic_report("A001-v9", "A001", seed=99)
    assert w.upload("dispA", "A001", rep).status_code == 201
    assert w.upload("dispA", "A001", rep).status_code == 200
    pid = w.patients["A001"]
    assert len(w.client.get(f"/api/v1/patients/{pid}/visits", headers=w.h("docA")).json()) == 2
    assert w.client.get(f"/api/v1/patients/{pid}", headers=w.h("docB")).status_code == 404
    dump = _all_text(w)
    assert "A001-v9" in dump  # the dump does see the stored rows ...
    for secret in ("Alice Ardent", "MRN-A001", "notes about"):
        assert secret not in dump  # ... but never the personal fields


def test_concurrent_identical_uploads_store_one_visit(db_world) -> None:  # type: ignore[no-untyped-def]
    w = db_world
    rep = synthetic_report("B001-race", "B001", seed=5)
    codes: list[int] = []
    barrier = threading.Barrier(4)

    def go() -> None:
        barrier.wait()
        codes.append(w.upload("dispB", "B001", rep, files=[("report.html", b"<html>r</html>")]).status_code)

    threads = [threading.Thread(target=go) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(codes) == [200, 200, 200, 201]
    with w.svc.sessions() as s:
        assert s.query(Visit).filter_by(trial="B001-race").count() == 1


def test_key_rotation_on_each_database(db_world) -> None:  # type: ignore[no-untyped-def]
    w = db_world
    w.svc.rotate_master_key()
    assert w.svc.retire_old_keys() == [1]
    pid = w.patients["B001"]
    assert w.client.get(f"/api/v1/patients/{pid}", headers=w.h("docB")).json()["name"] == "Bertha Bramble"


def test_a_long_non_ascii_code_is_bound_and_read_back(db_world) -> None:  # type: ignore[no-untyped-def]
    """The record binding holds the code JSON-escaped (6 characters per non-ASCII one): a 100-character
    code made 647 characters, more than patients.personal_bound's String(400) (PostgreSQL refused the row)."""
    from kinegait.server.models import Patient
    from kinegait.server.service import Service
    from sqlalchemy import select

    w = db_world
    code = "Žofie-Čížková-" + "ř" * 86
    assert len(code) == 100
    r = w.upload("dispA", code, synthetic_report("long-v1", code, seed=7), personal={"name": "Žofie Čížková"})
    assert r.status_code == 201, r.text
    pid = r.json()["patient_id"]
    got = w.client.get(f"/api/v1/patients/{pid}", headers=w.h("docA")).json()
    assert got["code"] == code and got["name"] == "Žofie Čížková"
    with w.svc.sessions() as s:
        bound = s.scalar(select(Patient.personal_bound).where(Patient.id == pid))
    assert bound is not None and len(bound) > 400
    cols = {c["name"]: c["type"] for c in inspect(w.svc.engine).get_columns("patients")}
    assert getattr(cols["personal_bound"], "length", None) is None  # unbounded text
    restarted = Service(w.svc.settings, engine=w.svc.engine)  # a start and a rotation read it again
    restarted.rotate_master_key()
    with restarted.sessions() as s:
        p = s.get(Patient, pid)
        assert p is not None and restarted.personal(p)["name"] == "Žofie Čížková"


def test_the_0003_downgrade_is_refused(tmp_path: Path) -> None:
    from alembic import command
    from kinegait.server.db import alembic_config, migrate

    url = f"sqlite:///{tmp_path / 'd.db'}"
    engine = make_engine(url)
    migrate(engine)
    with pytest.raises(RuntimeError, match="0003 cannot be downgraded"):
        command.downgrade(alembic_config(url), "0002")
    with engine.connect() as conn:  # still at the head (0004: one transaction, rolled back), the column there
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0004"
        assert "personal_bound" in {c["name"] for c in inspect(conn).get_columns("patients")}
    engine.dispose()
